"""Oracle measurements for speed and analysis: the simulator's true tips replace the vision
stages (segmenter, localizer, stereo), with the same timing (measurement rate and latency).

"oracle-2d": the true jaw tips projected into the left image, with Gaussian pixel and
disparity noise and a per-instrument dropout probability. "oracle-3d": the true s^c (exact
projection and disparity, no noise, no dropout) into the EKF.

True masks (`simulate --true-masks`, `segment=TrueMasks()`): the vision loop with the
renderer's own tool mask in place of the U-Net's (`TrueToolMask`); the localizer, stereo and
everything after run as in the vision loop, so its figures beside the U-Net's show what the
segmenter costs and what the rest of the chain does with perfect masks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageLabel16I

from endo_drake.measurement import DelayLine, StageTiming, TipMeasurements, tool_tip
from endo_drake.stations.camera import group_pixel, visible_jaw_groups

__all__ = ["OracleNoise", "OracleTips", "TrueMasks", "TrueToolMask", "oracle_measurements"]


@dataclasses.dataclass(frozen=True)
class OracleNoise:
    """Noise of oracle-2d: pixel and disparity standard deviations (px of the controller's
    images) and the probability that an instrument is missed in a frame."""

    pixel_px: float = 0.5
    disparity_px: float = 0.05
    dropout: float = 0.05

    def __post_init__(self) -> None:
        if self.pixel_px < 0 or self.disparity_px < 0 or not 0.0 <= self.dropout <= 1.0:
            raise ValueError(f"OracleNoise: need noise >= 0 and dropout in [0, 1], got {self}")


EXACT = OracleNoise(0.0, 0.0, 0.0)


def oracle_measurements(true_tips, t: float, index: int, fx: float, baseline: float,
                        image_size: tuple[int, int], noise: OracleNoise = EXACT,
                        seed: int = 0, merge_px: float = 0.0) -> TipMeasurements:
    """TipMeasurements of the visible true jaw tips (stations.camera.TrueTip list) at time t,
    frame `index`; the noise is drawn from a generator seeded by (seed, index). Two jaw tips
    closer than merge_px (closed jaws) are one tip, as the localizer sees them."""
    # The exact oracle draws nothing (a generator costs more than the rest of the frame).
    rng = None if noise == EXACT else np.random.default_rng([seed, index])
    tools = []
    for side in ("left", "right"):
        groups = visible_jaw_groups(true_tips, side, merge_px)
        if not groups or (rng is not None and rng.random() < noise.dropout):
            continue
        xy = np.array([group_pixel(g) for g in groups], float)
        d = np.array([sum(fx * baseline / tip.p_C[2] for tip in g) / len(g) for g in groups])
        xy = xy + rng.normal(0.0, noise.pixel_px, xy.shape) if noise.pixel_px else xy
        d = d + rng.normal(0.0, noise.disparity_px, d.shape) if noise.disparity_px else d
        tools.append(tool_tip(side, xy, d))
    return TipMeasurements(t, index, tuple(tools), "ok" if tools else "no tips", image_size)


class OracleTips(LeafSystem):
    """true_tips (abstract list of TrueTip) -> tip_measurements (TipMeasurements), sampled
    like FrameLatency (at k T + step) and released `timing.delay_s` after capture."""

    def __init__(self, timing: StageTiming, fx: float, baseline: float,
                 image_size: tuple[int, int], noise: OracleNoise = EXACT, seed: int = 0,
                 merge_px: float = 0.0) -> None:
        super().__init__()
        self.timing, self.fx, self.baseline, self.merge_px = timing, fx, baseline, merge_px
        self.image_size, self.noise, self.seed = image_size, noise, seed
        self._true_tips = self.DeclareAbstractInputPort("true_tips", AbstractValue.Make([]))
        self._line = self.DeclareAbstractState(AbstractValue.Make((0, DelayLine(
            timing.delay_s))))
        self.DeclarePeriodicUnrestrictedUpdateEvent(timing.period, timing.capture_offset,
                                                    self._capture)
        self.DeclareAbstractOutputPort(
            "tip_measurements", lambda: AbstractValue.Make(TipMeasurements()), self._release,
            prerequisites_of_calc={self.time_ticket(),
                                   self.abstract_state_ticket(self._line)})

    def _capture(self, context, state) -> None:
        count, line = context.get_abstract_state(self._line).get_value()
        # The frame time is the cameras' sample time k T (the capture runs one step later).
        t = context.get_time() - self.timing.capture_offset
        m = oracle_measurements(self._true_tips.Eval(context), t, count, self.fx,
                                self.baseline, self.image_size, self.noise, self.seed,
                                self.merge_px)
        state.get_mutable_abstract_state(self._line).set_value((count + 1, line.pushed(t, m)))

    def _release(self, context, output) -> None:
        _, line = context.get_abstract_state(self._line).get_value()
        m = line.latest(context.get_time())
        output.set_value(TipMeasurements() if m is None else m)


class TrueMasks:
    """The `segment` of a closed loop (MakeClosedLoop, simulate) whose segmenter is the
    simulator's tool mask of each left frame (TrueToolMask): a simulated station only."""

    def __repr__(self) -> str:
        return "TrueMasks()"

    def __eq__(self, other) -> bool:
        return isinstance(other, TrueMasks)

    def __hash__(self) -> int:
        return hash(TrueMasks)


class TrueToolMask(LeafSystem):
    """label_image (ImageLabel16I, the station's left_label_image: body labels, kEmpty outside
    the optics' disc) -> tool_mask (bool (height, width), the pixels of the graspers' bodies:
    any label in `tool_labels`)."""

    def __init__(self, tool_labels, width: int, height: int) -> None:
        super().__init__()
        self.tool_labels = np.array(sorted(tool_labels), np.int16)
        if self.tool_labels.size == 0:
            raise ValueError("TrueToolMask: no tool labels (the plant has no grasper bodies)")
        self._label = self.DeclareAbstractInputPort("label_image", AbstractValue.Make(
            ImageLabel16I(width, height)))
        self.DeclareAbstractOutputPort(
            "tool_mask", lambda: AbstractValue.Make(np.zeros((height, width), bool)),
            self._calc)

    def _calc(self, context, output) -> None:
        label = np.asarray(self._label.Eval(context).data)[..., 0]
        output.set_value(np.isin(label, self.tool_labels))
