"""Typed scenarios: every number of a run, with its unit, loaded from YAML.

(No `from __future__ import annotations` here: yaml_load_typed reads real field types.)

A scenario is a tree of dataclasses read with pydrake.common.yaml.yaml_load_typed. The defaults
are the paper's numbers (docs/design.md, "Configuration"); `endo_drake/scenarios/default.yaml`
writes them out. Each field's metadata carries its valid range, so an unknown key, a wrong type
or an out-of-range value is a ScenarioError that names the file and the dotted field.

    scenario = load_scenario("default", overrides={"servo.gain_per_s": 2.0})

Later stages add their sections here.
"""


import copy
import dataclasses
import math
import re
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from endo_drake.estimation import EKFNoise, TipEKF
from endo_drake.kinematics import EndoscopeModel
from endo_drake.servo import METHODS
from endo_drake.supervision import (
    HorizonController,
    SupervisorConfig,
    SupervisorConfigError,
    Target,
)

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

#: the supervisor's defaults (the paper's numbers): the scenario's fields below that feed it
#: take their defaults from here, and its checks are theirs (Scenario._check)
_SUPERVISOR = SupervisorConfig()
#: SupervisorConfig field -> the scenario field it is read from (image_radius comes from
#: endoscope.field_of_view_deg)
SUPERVISOR_FIELDS = {
    "image_target_fraction": "hysteresis.image_target_fraction",
    "image_transition_fraction": "hysteresis.image_transition_fraction",
    "depth_zone_a_half_width_m": "hysteresis.depth_zone_a_half_width_m",
    "depth_violation_m": "hysteresis.depth_violation_m",
    "zone_c_sigma": "hysteresis.zone_c_sigma",
    "zone_c_confirmations": "hysteresis.zone_c_confirmations",
    "z_star_m": "servo.depth_target_m",
    "zoom_step_m": "supervision.zoom_step_m",
    "zoom_min_m": "supervision.zoom_min_m",
    "zoom_max_m": "supervision.zoom_max_m",
    "max_gap_s": "estimation.max_gap_s",
    "lost_timeout_s": "supervision.instruments_lost_timeout_s",
    "grab_force_n": "supervision.grab_force_n",
    "release_force_n": "supervision.release_force_n",
    "release_time_s": "supervision.release_time_s",
    "target": "supervision.initial_target",
    "dominance": "supervision.dominance",
    "horizon_enabled": "supervision.horizon_enabled",
}

__all__ = [
    "RETIRED_FIELDS",
    "SCENARIO_DIR",
    "SUPERVISOR_FIELDS",
    "Scenario",
    "ScenarioError",
    "available_scenarios",
    "load_scenario",
    "parse_override",
    "scenario_to_yaml",
]


class ScenarioError(ValueError):
    """A scenario file or override is wrong; the message names the source and the field."""


#: fields that were renamed or removed: what a file that still has them is told
RETIRED_FIELDS = {
    "hysteresis.depth_target_m": "renamed hysteresis.depth_zone_a_half_width_m (zone A's "
                                 "half-width; z* is servo.depth_target_m)",
    "camera.row_interleaved_stereo": "removed: hardware.camera_layout says how captured "
                                     "frames hold the pair",
    "camera.content_crop_px": "removed: the segmentation area is the square around the "
                              "content disc found in each frame",
    "robot.workspace_cube_mm": "removed: the commanded tip's workspace is hardware."
                               "min_insertion_m, max_insertion_m and max_tilt_deg",
    "robot.envelope_mm": "removed: it was never a limit of the simulated arm",
    "robot.continuous_force_n": "removed: robot.peak_force_n is the arm's force limit",
    "robot.gravity_compensation_n": "removed: the simulated arm compensates its own gravity",
}


def _field(default: Any, *, ge: float | None = None, gt: float | None = None,
           le: float | None = None, lt: float | None = None,
           choices: tuple[str, ...] | None = None, length: int | None = None) -> Any:
    """A dataclass field with its valid range (applied to each entry of a list)."""
    metadata = {"ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "length": length}
    metadata = {k: v for k, v in metadata.items() if v is not None}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass
class EndoscopeConfig:
    """The endoscope (Karl Storz Tipcam1 S 3D ORL in the paper)."""

    oblique_angle_deg: float = _field(30.0, ge=-90.0, le=90.0)
    # p^t_c, the camera's optical centre in the shaft tip frame {t}, m.
    camera_offset_m: list[float] = _field([0.0, 0.0, 0.0], ge=-0.1, le=0.1, length=3)
    # The shaft's diameter (the simulated scope's geometry).
    shaft_diameter_mm: float = _field(4.0, gt=0.0, le=20.0)
    # Distance between the left and right optical centres.
    stereo_baseline_mm: float = _field(1.6, gt=0.0, le=20.0)
    # Full field of view (the paper's servo simulation used 120 deg).
    field_of_view_deg: float = _field(120.0, gt=0.0, lt=180.0)

    def model(self) -> EndoscopeModel:
        """The kinematic model of this endoscope."""
        return EndoscopeModel(np.deg2rad(self.oblique_angle_deg), tuple(self.camera_offset_m))


@dataclasses.dataclass
class CameraConfig:
    """The stereo video chain (Image1 S D3-LINK + Epiphan DVI2PCIe Duo in the paper)."""

    width_px: int = _field(1920, gt=0)
    height_px: int = _field(1080, gt=0)
    frame_rate_hz: float = _field(60.0, gt=0.0)
    # (How captured frames hold the pair is hardware.camera_layout.)
    # Side of the image the segmenter and the localizer work on.
    localization_size_px: int = _field(256, gt=0)
    # NCC stereo window side at 1920x1080 (scaled with the images; 64 in the paper).
    stereo_window_px: int = _field(64, ge=8, le=512)
    # > 0: refuse a tip's disparity when the match of the tool's pixels alone and that with
    # their rim (the silhouette) are more than this fraction apart (stereo.match_disparity's
    # consistency, on the loop's fast path; ours); 0: no check, as the paper.
    stereo_consistency: float = _field(0.0, ge=0.0, le=1.0)
    # A tip's disparity is refused ("no clear match") when the NCC peak is below this
    # (stereo.match_disparity's min_score, on the loop's fast path).
    stereo_min_score: float = _field(0.5, ge=-1.0, le=1.0)
    # > 0: the instruments' shaft diameter (mm; 5: the simulated graspers'); a tip's
    # disparity more than stereo_shaft_tolerance (a log ratio) from the one the shaft's
    # apparent width implies is refused (vision.shaft_width, on the loop's fast path; ours);
    # 0: no check, as the paper.
    stereo_shaft_diameter_mm: float = _field(5.0, ge=0.0, le=30.0)
    stereo_shaft_tolerance: float = _field(0.3, gt=0.0, le=3.0)
    # Each tip's disparity corrected for the tool behind the tip in its NCC window, by the
    # shaft width's line (vision.shaft_width.disparity_at_tip, on the loop's fast path; ours).
    stereo_shaft_correction: bool = False
    # A masked stereo window the tool fills too little of shrinks about the tip before the
    # whole window is matched (stereo.match_disparity's shrink, on the loop's fast path; ours).
    stereo_shrink_window: bool = False
    # A part of the tool mask that only enters the view (its skeleton never leaves the entry
    # zone: a jaw's end inside the rim) gets a tip at its innermost pixel
    # (tooltips.LocalizerParams.entering_tips, on the loop's fast path; ours).
    entering_tips: bool = False
    # Each part of the segmenter's mask grown into the pixels beside it of its colour and
    # not its surround's (vision.mask_completion, on the loop's fast path; ours): a shaft
    # the segmenter marked in strips, whole. False: the segmenter's mask as it is (paper).
    complete_masks: bool = True

    @property
    def shaft_diameter_m(self) -> float | None:
        """stereo_shaft_diameter_mm in m, as FrameToMeasurement takes it (None: no check)."""
        return self.stereo_shaft_diameter_mm / 1000.0 or None


@dataclasses.dataclass
class MeasurementConfig:
    """When tip measurements reach the controller."""

    # Frame to measurement: 230 ms framegrabber + 110 ms pipeline in the paper.
    delay_s: float = _field(0.34, ge=0.0, le=10.0)
    rate_hz: float = _field(9.0, gt=0.0, le=1000.0)
    # Wall-clock seconds a frame's vision may take from its capture (when it runs in the
    # worker, delay_s > 0); a frame that takes longer is dropped and counted (ours).
    vision_budget_s: float = _field(2.0, gt=0.0, le=600.0)


@dataclasses.dataclass
class ServoConfig:
    """The visual servo (the paper, "Configuration of the autonomous endoscope for the study")."""

    method: str = _field("hybrid", choices=METHODS)
    # lambda: the inverse of the error's time constant (not given in the paper; ours).
    gain_per_s: float = _field(1.0, gt=0.0, le=100.0)
    # z* of s* = (0, 0, z*): the desired camera-to-tip distance.
    depth_target_m: float = _field(_SUPERVISOR.z_star_m, gt=0.0, le=1.0)
    tip_speed_limit_m_per_s: float = _field(0.02, gt=0.0, le=1.0)
    # Hybrid: PBVS while ||e_n|| >= blend_start, 3D IBVS once ||e_n|| <= blend_end.
    blend_start: float = _field(0.6, ge=0.0)
    blend_end: float = _field(0.3, ge=0.0)

    @property
    def blend(self) -> tuple[float, float]:
        """(start, end) as servo.tip_velocity takes it."""
        return (self.blend_start, self.blend_end)

    @property
    def s_star(self) -> np.ndarray:
        """s* = (0, 0, z*) in {c}, m."""
        return np.array([0.0, 0.0, self.depth_target_m])

    def _check(self, path: str) -> None:
        if not self.blend_start > self.blend_end:
            raise ScenarioError(f"{path}.blend_start: {self.blend_start} must be greater than "
                                f"{path}.blend_end ({self.blend_end})")


@dataclasses.dataclass
class FixtureConfig:
    """The soft virtual fixture that makes the arm track the servo's trajectory."""

    stiffness_n_per_mm: float = _field(0.3, gt=0.0, le=100.0)
    # The torsional spring holding the roll reference, and the joints' light damping while
    # tracking (ours).
    roll_stiffness_n_m_per_rad: float = _field(2.0, gt=0.0)
    joint_damping_n_m_s_per_rad: float = _field(0.02, ge=0.0)


@dataclasses.dataclass
class HysteresisConfig:
    """Zones A (target), B (transition), C (violation), in the image and along the view."""

    # Fractions of the endoscopic image radius: A is the inner 40 %, B the next 20 %.
    image_target_fraction: float = _field(_SUPERVISOR.image_target_fraction, gt=0.0, lt=1.0)
    image_transition_fraction: float = _field(_SUPERVISOR.image_transition_fraction, ge=0.0,
                                              lt=1.0)
    # Depth: A is z* +- 3 cm (its half-width), C starts 5 cm away from z* (z* itself is
    # servo.depth_target_m).
    depth_zone_a_half_width_m: float = _field(_SUPERVISOR.depth_zone_a_half_width_m, gt=0.0,
                                              le=1.0)
    depth_violation_m: float = _field(_SUPERVISOR.depth_violation_m, gt=0.0, le=1.0)
    # A correction starts on a zone C the tip estimate is sure of: beyond C's border by this
    # many of its standard deviations (the EKF's covariance), on a track that has accepted
    # this many measurements since it (re)started (ours: issue 28).
    zone_c_sigma: float = _field(_SUPERVISOR.zone_c_sigma, ge=0.0)
    zone_c_confirmations: int = _field(_SUPERVISOR.zone_c_confirmations, ge=0)


@dataclasses.dataclass
class EstimationConfig:
    """The tip EKF (estimation.TipEKF; the noise defaults are explained in EKFNoise)."""

    # Dead reckoning bridges gaps up to this long; after it the estimate is stale.
    max_gap_s: float = _field(_SUPERVISOR.max_gap_s, gt=0.0, le=60.0)
    # Velocity decay lambda_s = exp(-dt / this) per step.
    velocity_time_constant_s: float = _field(2.0, gt=0.0)
    pixel_noise_px: float = _field(2.0, gt=0.0)
    # px of the scenario camera (scaled to the images measured): 0.5 with the shaft-width
    # check, which leaves the disparities within about 10 % (README "Tooltip localization
    # and stereo"); 2.0 before it (EKFNoise's default, the NCC's error with outliers).
    disparity_noise_px: float = _field(0.5, gt=0.0)
    acceleration_noise_m_s2: float = _field(0.03, gt=0.0)
    position_noise_m_sqrt_s: float = _field(0.0005, gt=0.0)
    maneuver_speed_m_s: float = _field(0.02, gt=0.0)
    # Squared Mahalanobis distance above which a measurement is rejected (chi2, 3 dof, 99.9 %).
    gate_mahalanobis_sq: float = _field(16.266, gt=0.0)
    # Correct the state of the frame's capture time, not of its arrival (the measurement
    # delay), and predict it forward to now with the camera motion since (ours; off by
    # default: better with exact measurements, not yet with the segmenter's, README "Tip
    # EKF"; the paper takes each measurement as of its arrival).
    compensate_delay: bool = False
    # A tip whose disparity stereo could not measure corrects the image position of a running
    # estimate (the EKF's u, v rows; ours: the paper's loop leaves such a tip out).
    image_only_updates: bool = False

    def noise(self, pixel_scale: float = 1.0) -> EKFNoise:
        """The EKF's noise model; pixel_scale converts the scenario camera's pixels (in which
        the pixel and disparity noise are given) to those of the images measured."""
        return EKFNoise(pixel_px=self.pixel_noise_px * pixel_scale,
                        disparity_px=self.disparity_noise_px * pixel_scale,
                        acceleration_m_s2=self.acceleration_noise_m_s2,
                        position_m_sqrt_s=self.position_noise_m_sqrt_s,
                        maneuver_speed_m_s=self.maneuver_speed_m_s)

    def tip_filter(self, fx: float, fy: float, cx: float, cy: float, baseline: float,
                   dt: float, pixel_scale: float = 1.0) -> TipEKF:
        """A TipEKF for a rectified camera (px, m) stepped every dt s, with this section's
        noise, velocity time constant, gate and gap; with compensate_delay it keeps the steps
        of the last max_gap_s (a measurement older than that finds the estimate stale)."""
        lag_steps = int(math.ceil(self.max_gap_s / dt)) + 1 if self.compensate_delay else 0
        return TipEKF(fx, fy, cx, cy, baseline, dt,
                      velocity_time_constant=self.velocity_time_constant_s,
                      noise=self.noise(pixel_scale), gate=self.gate_mahalanobis_sq,
                      max_gap=self.max_gap_s, max_lag_steps=lag_steps,
                      image_updates=self.image_only_updates)


@dataclasses.dataclass
class SupervisionConfig:
    """Operating modes."""

    # Instruments lost for longer than this: fall back to comanipulation.
    instruments_lost_timeout_s: float = _field(_SUPERVISOR.lost_timeout_s, gt=0.0)
    # The human grabs the scope above grab_force_n; AIT resumes once the force stayed below
    # release_force_n for release_time_s.
    grab_force_n: float = _field(_SUPERVISOR.grab_force_n, gt=0.0)
    release_force_n: float = _field(_SUPERVISOR.release_force_n, gt=0.0)
    release_time_s: float = _field(_SUPERVISOR.release_time_s, ge=0.0)
    # What AIT tracks at start (the paper's users: the right, dominant hand) and w_d.
    initial_target: str = _field(_SUPERVISOR.target.value,
                                 choices=tuple(t.value for t in Target))
    dominance: float = _field(_SUPERVISOR.dominance, ge=0.0, le=1.0)
    # "zoom in" / "zoom out" change z* by this; z* stays within [zoom_min_m, zoom_max_m].
    zoom_step_m: float = _field(_SUPERVISOR.zoom_step_m, gt=0.0)
    zoom_min_m: float = _field(_SUPERVISOR.zoom_min_m, gt=0.0)
    zoom_max_m: float = _field(_SUPERVISOR.zoom_max_m, gt=0.0)
    # Horizon controller: roll about the shaft so the image's x axis is horizontal; "up" in {i}.
    horizon_enabled: bool = _SUPERVISOR.horizon_enabled
    horizon_gain_per_s: float = _field(2.0, gt=0.0)
    horizon_max_rate_rad_s: float = _field(0.5, gt=0.0)
    horizon_up_in_incision: list[float] = _field([0.0, -1.0, 0.0], ge=-1.0, le=1.0, length=3)

    def _check(self, path: str) -> None:
        if np.linalg.norm(self.horizon_up_in_incision) < 0.5:
            raise ScenarioError(f"{path}.horizon_up_in_incision: must be a direction "
                                f"(norm about 1), got {self.horizon_up_in_incision}")


@dataclasses.dataclass
class RobotConfig:
    """The Haption Virtuose 6D holding the endoscope."""

    # The largest force the arm applies at the scope's tip (the Virtuose 6D's peak force):
    # the simulated fixture's tip force saturates there.
    peak_force_n: float = _field(35.0, gt=0.0)


@dataclasses.dataclass
class StationConfig:
    """The simulated station (stations.sim): geometry, plant, fixture and rendering."""

    time_step_s: float = _field(0.002, gt=0.0, le=0.01)
    # Incision point of the endoscope on the trainer's top wall, world frame (z up), m.
    incision_position_m: list[float] = _field([0.0, 0.0, 0.25], ge=-2.0, le=2.0, length=3)
    arm_base_position_m: list[float] = _field([-0.45, 0.0, 0.25], ge=-2.0, le=2.0, length=3)
    endoscope_length_m: float = _field(0.30, gt=0.05, le=1.0)
    # (theta1, theta2, l, roll) of the endoscope at start and of the "home" overview pose.
    initial_q: list[float] = _field([0.0, 0.0, 0.08, 0.0], ge=-3.2, le=3.2, length=4)
    home_q: list[float] = _field([0.0, 0.0, 0.06, 0.0], ge=-3.2, le=3.2, length=4)
    # The RCM: a stiff spring pulling the shaft's line through the incision (ours).
    rcm_stiffness_n_per_mm: float = _field(5.0, gt=0.0)
    # The reference's acceleration limit (the speed limit is servo.tip_speed_limit_m_per_s).
    tip_acceleration_limit_m_s2: float = _field(0.1, gt=0.0)
    damping_ratio: float = _field(1.0, gt=0.0, le=5.0)
    # Joint damping in comanipulation ("tremor-eliminating"), N m s/rad.
    comanipulation_damping: float = _field(0.5, ge=0.0)
    # Rendered images: the camera's resolution scaled by this (1920x1080 * 0.25 = 480x270).
    render_scale: float = _field(0.25, gt=0.0, le=1.0)
    render_cameras: bool = True
    # Also render the label and depth images (ground truth; the closed loop needs neither).
    render_truth_images: bool = True
    # The closed loop's cameras render at this scale instead (colour only): stereo needs the
    # pixels (at 0.25 a tip 12 cm away has 1 px of disparity, at 0.5 it has 2).
    closed_loop_render_scale: float = _field(0.5, gt=0.0, le=1.0)
    vignetting: float = _field(0.45, ge=0.0, le=1.0)
    # The spot light on the scope: intensity, cone (deg), quadratic attenuation (1/m^2).
    light_intensity: float = _field(1.6, gt=0.0)
    light_cone_deg: float = _field(75.0, gt=0.0, lt=180.0)
    light_attenuation_quadratic: float = _field(12.0, ge=0.0)
    light_attenuation_constant: float = _field(0.3, ge=0.0)
    light_attenuation_linear: float = _field(0.0, ge=0.0)
    # Diffuse colour (RGB, 0..1) of the graspers' shafts: black plastic by default; a light
    # grey renders steel instruments (the segmentation data set draws both).
    grasper_shaft_rgb: list[float] = _field([0.07, 0.07, 0.08], ge=0.0, le=1.0, length=3)
    # Grasper joints (pivot_y, pivot_x, insertion m, roll, jaw_a, jaw_b) held until the
    # simulated surgeon drives them; the defaults put both tips in view.
    left_grasper_q: list[float] = _field([0.4967, 0.5953, 0.1928, 0.0, 0.3, 0.3], ge=-3.2, le=3.2,
                                          length=6)
    right_grasper_q: list[float] = _field([-0.4967, 0.5952, 0.1928, 0.0, 0.0, 0.0], ge=-3.2, le=3.2,
                                           length=6)
    render_rate_hz: float = _field(10.0, gt=0.0, le=240.0)
    # The graspers' joint PD gains (pivot_y, pivot_x in N m/rad and N m s/rad, insertion in
    # N/m and N s/m, roll, jaw_a, jaw_b), with which they follow the simulated surgeon.
    grasper_kp: list[float] = _field([20.0, 20.0, 400.0, 1.0, 0.5, 0.5], gt=0.0, length=6)
    grasper_kd: list[float] = _field([0.5, 0.5, 8.0, 0.02, 0.005, 0.005], ge=0.0, length=6)
    # The arm's joint angles (rad) where inverse kinematics starts: the solution nearest
    # to this elbow-up posture is the one the arm takes.
    arm_ik_guess: list[float] = _field([0.0, -0.6, 1.5, 0.0, 0.6, 0.0], ge=-3.2, le=3.2,
                                       length=6)

    def _check(self, path: str) -> None:
        for name in ("initial_q", "home_q"):
            if not getattr(self, name)[2] > 0.0:
                raise ScenarioError(f"{path}.{name}[2]: the inserted length l must be > 0")


@dataclasses.dataclass
class SurgeonConfig:
    """The simulated surgeon of the station (surgeon.plan_lastt)."""

    enabled: bool = True
    seed: int = _field(0, ge=0)
    pins: int = _field(12, ge=1, le=12)
    speed_m_s: float = _field(0.03, gt=0.0, le=1.0)
    fast_speed_m_s: float = _field(0.12, gt=0.0, le=2.0)
    fast_move_probability: float = _field(0.15, ge=0.0, le=1.0)
    pause_s: float = _field(0.4, ge=0.0, le=10.0)
    dominant: str = _field("right", choices=("left", "right"))


# The options of an LCM udpm:// URL (lcm-udpm's URL parser knows no others).
_UDPM_OPTIONS = ("ttl", "recv_buf_size")


def lcm_url_problem(url: str) -> str | None:
    """What is wrong with an LCM URL for this project (None: nothing): it must be `memq://`
    (this process) or `udpm://GROUP:PORT?ttl=0` with GROUP an IPv4 multicast address, PORT in
    1..65535, ttl exactly 0 (the packets never leave this machine), each option once and only
    LCM's own options (`ttl`, `recv_buf_size`). Parsed, not searched: `?ttl=05` is ttl 5."""
    import ipaddress
    import urllib.parse
    if url == "memq://":
        return None
    parts = urllib.parse.urlsplit(url)
    if parts.scheme == "memq":
        return "memq:// takes nothing after the scheme"
    if parts.scheme != "udpm":
        return f"scheme {parts.scheme or '(none)'!r} is neither memq nor udpm"
    if parts.path or parts.fragment:
        return "a udpm URL is udpm://GROUP:PORT?OPTIONS, with no path or fragment"
    host, _, port = parts.netloc.rpartition(":")
    try:
        group = ipaddress.IPv4Address(host)
    except ValueError:
        return f"{parts.netloc!r} is not GROUP:PORT with an IPv4 multicast group"
    if not group.is_multicast:
        return f"{host} is not a multicast group (224.0.0.0/4)"
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        return f"port {port or '(none)'!r} is not in 1..65535"
    try:
        pairs = urllib.parse.parse_qsl(parts.query, keep_blank_values=True,
                                       strict_parsing=bool(parts.query))
    except ValueError:
        return f"options {parts.query!r} are not KEY=VALUE&..."
    keys = [k for k, _ in pairs]
    for key in keys:
        if key not in _UDPM_OPTIONS:
            return f"option {key!r} is not one of LCM's ({', '.join(_UDPM_OPTIONS)})"
        if keys.count(key) > 1:
            return f"option {key!r} is given {keys.count(key)} times"
    options = dict(pairs)
    if options.get("ttl") != "0":
        return ("no ttl=0 (multicast with a ttl above 0 leaves the machine)" if "ttl" not in
                options else f"ttl={options['ttl']} is not 0 (the packets would leave the "
                             f"machine)")
    if "recv_buf_size" in options and not options["recv_buf_size"].isdigit():
        return f"recv_buf_size={options['recv_buf_size']} is not a whole number of bytes"
    return None


@dataclasses.dataclass
class HardwareConfig:
    """The hardware station (stations.hardware) and its simulated driver: the LCM link to the
    Virtuose driver, the camera, and the link's safety limits (stations.link documents the
    messages)."""

    # LCM URL. memq:// keeps the link inside one process (the simulated driver, tests); a
    # driver in another process on this machine: udpm://239.255.76.67:7667?ttl=0.
    lcm_url: str = "memq://"
    status_channel: str = "VIRTUOSE_STATUS"
    command_channel: str = "VIRTUOSE_COMMAND"
    image_channel: str = "ENDOSCOPE_IMAGES"
    # The driver publishes its status and the station its commands at these periods.
    status_period_s: float = _field(0.002, gt=0.0, le=0.1)
    command_period_s: float = _field(0.002, gt=0.0, le=0.1)
    # Status older than this: hold (no motion); older than comanipulation_after_s: the
    # comanipulation fallback, until the status is fresh again.
    status_timeout_s: float = _field(0.05, gt=0.0, le=10.0)
    comanipulation_after_s: float = _field(0.5, gt=0.0, le=60.0)
    # The (simulated) driver's own watchdog: no fresh command for this long -> comanipulation.
    driver_command_timeout_s: float = _field(0.1, gt=0.0, le=10.0)
    # Camera: "lcm" (images on image_channel) or a capture source for the framegrabber:
    # "device:N" (V4L2) or a video file; camera_layout of its frames; the stereo calibration
    # (JSON of endo-drake calibrate) rectifies them ("" = already rectified).
    camera: str = "lcm"
    camera_layout: str = _field("interleaved", choices=("mono", "side-by-side", "interleaved"))
    calibration_file: str = ""
    image_jpeg_quality: int = _field(0, ge=0, le=100)
    # Workspace of the reference tip in {i} (commands are clamped to it): inserted length
    # (m) and tilt of the shaft from the incision normal (deg).
    min_insertion_m: float = _field(0.02, gt=0.0)
    max_insertion_m: float = _field(0.2, gt=0.0)
    max_tilt_deg: float = _field(60.0, gt=0.0, lt=90.0)
    # Largest virtual-fixture stiffness a command may carry, N/mm.
    max_stiffness_n_per_mm: float = _field(2.0, gt=0.0)

    def _check(self, path: str) -> None:
        if not self.min_insertion_m < self.max_insertion_m:
            raise ScenarioError(f"{path}.min_insertion_m: must be below "
                                f"{path}.max_insertion_m")
        if not self.status_timeout_s < self.comanipulation_after_s:
            raise ScenarioError(f"{path}.status_timeout_s: must be shorter than "
                                f"{path}.comanipulation_after_s")
        for name in ("status_channel", "command_channel", "image_channel", "lcm_url"):
            if not getattr(self, name):
                raise ScenarioError(f"{path}.{name}: must not be empty")
        problem = lcm_url_problem(self.lcm_url)
        if problem:
            raise ScenarioError(f"{path}.lcm_url: {self.lcm_url!r}: {problem}; use memq:// or "
                                f"udpm://GROUP:PORT?ttl=0 (the link stays on this machine)")


@dataclasses.dataclass
class Scenario:
    """Everything one run needs; see the section classes for units."""

    name: str = "default"
    endoscope: EndoscopeConfig = dataclasses.field(default_factory=EndoscopeConfig)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    measurement: MeasurementConfig = dataclasses.field(default_factory=MeasurementConfig)
    servo: ServoConfig = dataclasses.field(default_factory=ServoConfig)
    fixture: FixtureConfig = dataclasses.field(default_factory=FixtureConfig)
    hysteresis: HysteresisConfig = dataclasses.field(default_factory=HysteresisConfig)
    estimation: EstimationConfig = dataclasses.field(default_factory=EstimationConfig)
    supervision: SupervisionConfig = dataclasses.field(default_factory=SupervisionConfig)
    robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)
    station: StationConfig = dataclasses.field(default_factory=StationConfig)
    surgeon: SurgeonConfig = dataclasses.field(default_factory=SurgeonConfig)
    hardware: HardwareConfig = dataclasses.field(default_factory=HardwareConfig)

    def _check(self, path: str) -> None:
        if not self.name:
            raise ScenarioError("name: must not be empty")
        try:  # the supervisor's checks of the fields that feed it, in the scenario's names
            self.supervisor_config()
        except SupervisorConfigError as e:
            words = re.compile(r"\b(" + "|".join(SUPERVISOR_FIELDS) + r")\b")
            problem = words.sub(lambda m: SUPERVISOR_FIELDS[m.group(1)], e.problem)
            raise ScenarioError(f"{SUPERVISOR_FIELDS[e.field]}: {problem}") from None

    def horizon_controller(self) -> HorizonController:
        """The horizon (roll) controller of the supervision section."""
        sup = self.supervision
        return HorizonController(tuple(sup.horizon_up_in_incision), sup.horizon_gain_per_s,
                                 sup.horizon_max_rate_rad_s)

    def supervisor_config(self) -> SupervisorConfig:
        """The supervisor's configuration from the hysteresis, supervision, servo, estimation
        and endoscope sections."""
        values = {}
        for name, dotted in SUPERVISOR_FIELDS.items():
            section, field = dotted.split(".")
            values[name] = getattr(getattr(self, section), field)
        values["target"] = Target(values["target"])
        return SupervisorConfig(
            image_radius=float(np.tan(np.deg2rad(self.endoscope.field_of_view_deg) / 2.0)),
            **values)


# ---------------------------------------------------------------------------------------------
# Checking raw YAML against the schema (so errors name the dotted field).

def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _is_number_text(value: Any) -> bool:
    """YAML 1.1 reads '1e-2' as a string; Drake's loader takes it as a float, so do we."""
    if not isinstance(value, str):
        return False
    try:
        float(value)
    except ValueError:
        return False
    return True


def _check_raw(value: Any, tp: Any, path: str) -> None:
    """Raise ScenarioError when raw YAML `value` cannot be a `tp` (recursing into dataclasses)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ScenarioError(f"{path or '<top>'}: expected a mapping of "
                                f"{_type_name(tp)} fields, got {value!r}")
        hints = typing.get_type_hints(tp)
        known = [f.name for f in dataclasses.fields(tp)]
        for key, item in value.items():
            sub = f"{path}.{key}" if path else str(key)
            if key not in known:
                if sub in RETIRED_FIELDS:
                    raise ScenarioError(f"{sub}: {RETIRED_FIELDS[sub]}")
                raise ScenarioError(f"{sub}: unknown field; {_type_name(tp)} has "
                                    f"{', '.join(known)}")
            _check_raw(item, hints[key], sub)
    elif origin is list:
        if not isinstance(value, list):
            raise ScenarioError(f"{path}: expected a list, got {value!r}")
        (item_tp,) = typing.get_args(tp)
        for i, item in enumerate(value):
            _check_raw(item, item_tp, f"{path}[{i}]")
    elif tp is float:
        if isinstance(value, bool) or not (isinstance(value, int | float)
                                           or _is_number_text(value)):
            raise ScenarioError(f"{path}: expected a number, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{path}: expected an integer, got {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{path}: expected true or false, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path}: expected a string, got {value!r}")
    else:  # pragma: no cover - a schema type this checker does not know yet
        raise TypeError(f"{path}: scenario field type {tp} is not supported by the checker")


def _check_value(value: Any, meta: Mapping[str, Any], path: str) -> None:
    if isinstance(value, list):
        if "length" in meta and len(value) != meta["length"]:
            raise ScenarioError(f"{path}: expected {meta['length']} entries, got {len(value)}")
        for i, item in enumerate(value):
            _check_value(item, meta, f"{path}[{i}]")
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(f"{path}: must be finite, got {value}")
    if "choices" in meta and value not in meta["choices"]:
        raise ScenarioError(f"{path}: {value!r} is not one of {', '.join(meta['choices'])}")
    bounds = {"ge": (lambda a, b: a >= b, ">="), "gt": (lambda a, b: a > b, ">"),
              "le": (lambda a, b: a <= b, "<="), "lt": (lambda a, b: a < b, "<")}
    for key, (ok, symbol) in bounds.items():
        if key in meta and not ok(value, meta[key]):
            raise ScenarioError(f"{path}: {value} is out of range (must be {symbol} {meta[key]})")


def _validate(obj: Any, path: str = "") -> None:
    """Ranges from field metadata, then each section's cross-field checks."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        sub = f"{path}.{f.name}" if path else f.name
        if dataclasses.is_dataclass(value):
            _validate(value, sub)
        else:
            _check_value(value, f.metadata, sub)
    check = getattr(obj, "_check", None)
    if check is not None:
        check(path)


# ---------------------------------------------------------------------------------------------

def available_scenarios() -> list[str]:
    """Names of the scenario files shipped in endo_drake/scenarios/."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def _resolve(name_or_path: str | Path) -> Path:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return path
    shipped = SCENARIO_DIR / f"{path.stem if path.suffix else path.name}.yaml"
    if path.parent == Path(".") and shipped.is_file():
        return shipped
    raise ScenarioError(f"{name_or_path}: no such scenario file; shipped scenarios are "
                        f"{', '.join(available_scenarios())}")


def _nest(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """{"a.b": 1} -> {"a": {"b": 1}}."""
    nested: dict[str, Any] = {}
    for dotted, value in overrides.items():
        keys = str(dotted).split(".")
        if not all(keys):
            raise ScenarioError(f"override {dotted!r}: empty field name")
        node = nested
        for key in keys[:-1]:
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"override {dotted!r}: {key} is set to a value and a section")
        node[keys[-1]] = value
    return nested


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a mapping holding a key twice (PyYAML keeps the last one
    silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            line = key_node.start_mark.line + 1
            if key in seen:
                raise ScenarioError(f"line {line}: key {key!r} is given twice (first on line "
                                    f"{seen[key]})")
            seen[key] = line
        return super().construct_mapping(node, deep=deep)


def _load(schema: type, text: str, defaults: Any, source: str) -> Any:
    try:
        raw = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader
    except yaml.YAMLError as e:
        raise ScenarioError(f"{source}: not valid YAML: {e}") from e
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None
    if raw is None:  # an empty or comment-only file: every field keeps its default
        return copy.deepcopy(defaults)
    try:
        _check_raw(raw, schema, "")
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None
    try:
        return yaml_load_typed(schema=schema, data=text, defaults=defaults)
    except (RuntimeError, ValueError, TypeError) as e:
        raise ScenarioError(f"{source}: {e}") from e


def load_scenario(name_or_path: str | Path = "default",
                  overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Load a scenario by name (a file in endo_drake/scenarios/) or by path to a YAML file.

    Keys absent from the file keep the defaults of the dataclasses. `overrides` maps dotted
    field names to values, e.g. {"servo.method": "pbvs", "endoscope.camera_offset_m": [0, 0,
    0.01]}, applied after the file.

    Raises:
        ScenarioError: the file is missing or not YAML, a key is unknown, a value has the wrong
            type or is out of range; the message names the file (or override) and the field.
    """
    path = _resolve(name_or_path)
    scenario = _load(Scenario, path.read_text(), Scenario(), str(path))
    if overrides:
        text = yaml.safe_dump(_nest(overrides))
        scenario = _load(Scenario, text, scenario, f"{path} (overrides)")
    try:
        _validate(scenario)
    except ScenarioError as e:
        source = f"{path} (overrides)" if overrides else str(path)
        raise ScenarioError(f"{source}: {e}") from None
    return scenario


def parse_override(text: str) -> tuple[str, Any]:
    """'servo.gain_per_s=2' -> ("servo.gain_per_s", 2); the value is read as YAML."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ScenarioError(f"override {text!r}: expected dotted.key=value")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as e:
        raise ScenarioError(f"override {text!r}: value is not valid YAML: {e}") from e


def scenario_to_yaml(scenario: Scenario) -> str:
    """The scenario as YAML that load_scenario reads back to an equal Scenario."""
    return yaml_dump_typed(scenario)
