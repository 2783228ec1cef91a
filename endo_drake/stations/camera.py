"""The endoscope's cameras in the simulated station: rendering set-up, the optics that make
the picture look endoscopic (circular content area on black, vignetting), and ground-truth
tool tips.

Camera frames follow Drake and OpenCV: x right, y down, z forward. The content area is the disc
inscribed in the image height; the field of view (scenario endoscope.field_of_view_deg, the
paper's simulation used 120 deg) spans that disc's diameter.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    RenderCameraCore,
    RenderLabel,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageLabel16I, ImageRgba8U

__all__ = ["EndoscopeOptics", "ImageTime", "TipProjector", "TrueTip", "TrueTips",
           "camera_info", "group_pixel", "render_cameras", "true_tip", "visible_jaw_groups"]


def camera_info(width: int, height: int, field_of_view_deg: float) -> CameraInfo:
    """Intrinsics whose inscribed disc (radius height/2) spans the field of view."""
    f = (height / 2.0) / np.tan(np.deg2rad(field_of_view_deg) / 2.0)
    return CameraInfo(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def render_cameras(info: CameraInfo, renderer: str) -> tuple[ColorRenderCamera,
                                                              DepthRenderCamera]:
    """Colour and depth cameras for an endoscope: clipping from 2 mm to 0.5 m."""
    core = RenderCameraCore(renderer, info, ClippingRange(0.002, 0.5), RigidTransform())
    return ColorRenderCamera(core), DepthRenderCamera(core, DepthRange(0.002, 0.5))


class EndoscopeOptics(LeafSystem):
    """Colour image -> endoscopic image: black outside the inscribed disc, vignetting inside
    (brightness 1 - strength r^2, r the normalized radius). Label image -> the same with
    RenderLabel.kEmpty outside the disc.

    With `rendered_width` the colour input is only the columns [x0, x0 + rendered_width) of
    the image, x0 = (width - rendered_width) // 2 (the camera renders the square around the
    disc, nothing of the black outside it); the output has the full width."""

    def __init__(self, width: int, height: int, vignetting: float = 0.45,
                 rendered_width: int | None = None) -> None:
        super().__init__()
        yy, xx = np.mgrid[0:height, 0:width]
        r = np.hypot(xx - (width - 1) / 2.0, yy - (height - 1) / 2.0) / (height / 2.0)
        self.inside = r <= 1.0
        gain = np.where(self.inside, 1.0 - vignetting * r**2, 0.0)
        self.rendered_width = int(rendered_width or width)
        self.x0 = (width - self.rendered_width) // 2
        # as 8-bit with an RGB channel each, for one saturating cv2.multiply per frame
        self.gain = np.repeat(np.round(255.0 * gain).astype(np.uint8)[..., None], 3, axis=2)
        # ... and on the rendered RGBA pixels, alpha x 255 / 255 (no RGB copy first)
        gain4 = np.concatenate([self.gain, np.full((height, width, 1), 255, np.uint8)], axis=2)
        self._gain_rendered = np.ascontiguousarray(gain4[:, self.x0:self.x0
                                                          + self.rendered_width])
        self._color_in = self.DeclareAbstractInputPort("color", AbstractValue.Make(
            ImageRgba8U(self.rendered_width, height)))
        self._label_in = self.DeclareAbstractInputPort("label", AbstractValue.Make(
            ImageLabel16I(width, height)))
        self.DeclareAbstractOutputPort("image", lambda: AbstractValue.Make(
            ImageRgba8U(width, height)), self._color)
        self.DeclareAbstractOutputPort("label_image", lambda: AbstractValue.Make(
            ImageLabel16I(width, height)), self._label)

    def shade(self, rgb: np.ndarray) -> np.ndarray:
        """The optics on a full-width (height, width, 3) uint8 RGB image: a new image, black
        outside the disc, vignetted inside (what the image port shows of that render)."""
        return cv2.multiply(np.ascontiguousarray(rgb), self.gain, scale=1.0 / 255.0)

    def _color(self, context, output) -> None:
        src = self._color_in.Eval(context).data
        out = output.get_mutable_value().mutable_data
        x0, x1 = self.x0, self.x0 + self.rendered_width
        product = cv2.multiply(np.asarray(src), self._gain_rendered, scale=1.0 / 255.0)
        if x0 == 0 and x1 == out.shape[1]:
            out[:] = product
            return
        out[:, x0:x1] = product
        out[:, :x0] = (0, 0, 0, 255)
        out[:, x1:] = (0, 0, 0, 255)

    def _label(self, context, output) -> None:
        src = self._label_in.Eval(context).data
        img = output.get_mutable_value()
        img.mutable_data[:] = np.where(self.inside[..., None], src, int(RenderLabel.kEmpty))


class ImageTime(LeafSystem):
    """image_time (1): the time of the cameras' last sample, s (they sample periodically from
    t = 0 with the same period; Drake's RgbdSensorDiscrete image_time port is abstract)."""

    def __init__(self, period: float) -> None:
        super().__init__()
        state = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._sample)
        self.DeclareStateOutputPort("image_time", state)

    def _sample(self, context, discrete_state) -> None:
        discrete_state.get_mutable_vector().SetAtIndex(0, context.get_time())


@dataclasses.dataclass(frozen=True)
class TrueTip:
    """A jaw tip: side ("left"/"right"), jaw ("a"/"b"), position in {c} (m), pixel (x, y) in
    the left image, and whether it is in view (in front, inside the content disc)."""

    side: str
    jaw: str
    p_C: tuple[float, float, float]
    pixel: tuple[float, float]
    visible: bool


class TrueTips(LeafSystem):
    """Ground-truth tips of both graspers from the plant's state (abstract list[TrueTip])."""

    def __init__(self, plant: MultibodyPlant, camera: Frame, tips: dict[tuple[str, str], Frame],
                 info: CameraInfo) -> None:
        super().__init__()
        self.plant, self.camera, self.tips, self.info = plant, camera, tips, info
        self.project = TipProjector(info)
        self.context = plant.CreateDefaultContext()
        self._plant_state = self.DeclareVectorInputPort("plant_state",
                                                        plant.num_multibody_states())
        self.DeclareAbstractOutputPort("true_tips", lambda: AbstractValue.Make([]), self._calc)

    def _calc(self, context, output) -> None:
        self.plant.SetPositionsAndVelocities(self.context, self._plant_state.Eval(context))
        output.set_value([
            self.project(side, jaw, self.plant.CalcRelativeTransform(
                self.context, self.camera, frame).translation())
            for (side, jaw), frame in self.tips.items()])


def group_pixel(group: list[TrueTip]) -> tuple[float, float]:
    """The pixel (x, y) of one tip of visible_jaw_groups: the mean of its jaw tips'."""
    return (sum(tip.pixel[0] for tip in group) / len(group),
            sum(tip.pixel[1] for tip in group) / len(group))


def visible_jaw_groups(true_tips, side: str, merge_px: float) -> list[list[TrueTip]]:
    """The visible jaw tips of one tool as the localizer sees them: each group is one tip,
    both jaws when they are closer than merge_px in the image (closed jaws), else one."""
    jaws = [t for t in true_tips if t.side == side and t.visible]
    if len(jaws) == 2 and np.hypot(jaws[0].pixel[0] - jaws[1].pixel[0],
                                   jaws[0].pixel[1] - jaws[1].pixel[1]) < merge_px:
        return [jaws]
    return [[j] for j in jaws]


class TipProjector:
    """TrueTips of points in {c} seen by a camera with intrinsics `info` (read once): visible
    when in front and inside the content disc (radius height / 2)."""

    def __init__(self, info: CameraInfo) -> None:
        self.fx, self.fy = info.focal_x(), info.focal_y()
        self.cx, self.cy = info.center_x(), info.center_y()
        self.mid_x, self.mid_y = (info.width() - 1) / 2.0, (info.height() - 1) / 2.0
        self.radius = info.height() / 2.0

    def __call__(self, side: str, jaw: str, p_C) -> TrueTip:
        x, y, z = (float(c) for c in (p_C.tolist() if isinstance(p_C, np.ndarray) else p_C))
        if z > 1e-6:
            u, v = self.fx * x / z + self.cx, self.fy * y / z + self.cy
            visible = math.hypot(u - self.mid_x, v - self.mid_y) <= self.radius
        else:
            u = v = float("nan")
            visible = False
        return TrueTip(side, jaw, (x, y, z), (u, v), visible)


def true_tip(side: str, jaw: str, p_C: np.ndarray, info: CameraInfo) -> TrueTip:
    """The TrueTip of a jaw tip at p_C (in {c}, m) seen by a camera with intrinsics `info`
    (TipProjector)."""
    return TipProjector(info)(side, jaw, p_C)
