"""Extended Kalman filter for a tool tip's 3D position (the paper, "EKF for tooltip 3D position
reconstruction").

State x = [s^c; sdot^i]: the tip position in the camera frame {c} (m) and its velocity in the
incision frame {i} (m/s). Transition, per step of dt seconds:

    s_k    = s + dt (R^c_i sdot + L_3D(s) t^c_c)      (own motion + the camera's apparent motion)
    sdot_k = decay * sdot                              (dead reckoning fades)

Observation, pixels of the rectified left image: z = [u, v, d] with u = x fx / z + cx,
v = y fy / z + cy, d = baseline fx / z (disparity = u_left - u_right).

Delayed measurements (ours; the paper takes each as of its arrival, 340 ms after capture):
a filter built with `max_lag_steps` > 0 keeps its last steps (state, covariance, the camera's
twist); `update(z, lag_steps=k)` corrects the state of k steps ago, when the frame was captured,
and predicts again through the k steps since with the camera motion recorded for them.

Pure numpy; no Drake.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from endo_drake.kinematics import as_finite_vector, cross3, skew
from endo_drake.signals import SIDES  # the instruments' sides, one filter each

ArrayLike = Sequence[float] | np.ndarray

#: 99.9 % quantile of chi-square with 3 degrees of freedom: the default Mahalanobis gate.
CHI2_3DOF_999 = 16.266
#: the same with 2 degrees of freedom: the gate of an image-only correction is the filter's
#: gate scaled by CHI2_2DOF_999 / CHI2_3DOF_999
CHI2_2DOF_999 = 13.816

__all__ = [
    "CHI2_3DOF_999",
    "MIN_DEPTH_M",
    "SIDES",
    "EKFNoise",
    "EstimatorState",
    "TipEKF",
    "UpdateResult",
    "project",
    "transition",
    "triangulate",
]


def project(s: ArrayLike, fx: float, fy: float, cx: float, cy: float,
            baseline: float) -> np.ndarray:
    """h(s): [u, v, d] in pixels for a point s in {c} (m) in front of the camera."""
    x, y, z = np.asarray(s, dtype=float)
    return np.array([x * fx / z + cx, y * fy / z + cy, baseline * fx / z])


def transition(x: np.ndarray, v: np.ndarray, w: np.ndarray, R_ci: np.ndarray, dt: float,
               decay: float) -> np.ndarray:
    """The state x = [s^c; sdot^i] after a step of dt s with the camera's twist [v; w] (of
    {c} in {c}) and R^c_i (module docstring). Plain array arithmetic, so that it also runs
    on AutoDiffXd arrays (systems.analysis_loop)."""
    s, sdot = x[:3], x[3:]
    s_next = s + dt * (R_ci @ sdot - v + cross3(s, w))  # L_3D(s) t = -v + s x w
    return np.concatenate([s_next, decay * sdot])


def triangulate(meas: ArrayLike, fx: float, fy: float, cx: float, cy: float,
                baseline: float) -> np.ndarray:
    """The inverse of project: s in {c} (m) from [u, v, d] (px), d > 0."""
    u, v, d = np.asarray(meas, dtype=float)
    z = baseline * fx / d
    return np.array([(u - cx) * z / fx, (v - cy) * z / fy, z])


@dataclasses.dataclass(frozen=True)
class EKFNoise:
    """Noise model (standard deviations), defaults chosen for the Tipcam at about 8 cm.

    Attributes:
        pixel_px: tip localization noise of u and v. 2 px at 1080p: the localizer's tip
            jitters by a few pixels between frames on a 200 px tool end.
        disparity_px: stereo matching noise of d. 2 px: NCC on a 64x64 window along rows
            (about 1 px) plus rectification error.
        acceleration_m_s2: the tip's unmodelled acceleration, held over a step, as a random walk
            on sdot^i; 3 cm/s^2, scaled up by maneuver detection (below).
        position_m_sqrt_s: a random walk on s^c for model error (calibration, the first-order
            L_3D integration); 0.5 mm/sqrt(s).
        initial_velocity_m_s: prior on sdot^i at initialization; 2 cm/s.
        maneuver_max_scale: maneuver detection multiplies the acceleration variance by the
            smoothed normalized innovation squared over its mean (3), up to this factor (25:
            the acceleration noise up to 15 cm/s^2 while the tip changes course).
        maneuver_smoothing: weight of the newest innovation in that average.
        maneuver_speed_m_s: a measurement outside the gate is re-tested with the covariance of
            a tip that moved at up to this speed since the last step (an abrupt start), and
            accepted if it then passes; jumps larger than about 1 cm at 8 cm depth stay
            rejected as outliers (a wrong tip).

    How they were chosen: on the simulated Tipcam (fx = 1400 px, 1.6 mm baseline, depth about
    8 cm, disparity about 28 px), tips moving on ellipses and reach-and-hold paths at 1-3.3 cm/s,
    measured at 9 Hz with 0.5 px noise, over a grid of these values and of the velocity time
    constant. With the defaults the depth RMS error is 2.1x lower than raw triangulation's for
    a tip moving at about 1 cm/s, 1.3-2.1x lower for faster or abrupt motion, never higher, and
    no maneuver is rejected as an outlier; the image error stays within 1 px of raw. Lower
    acceleration noise smooths depth more but lags (and gates) abrupt starts. `endo-drake
    analyze ekf` prints the figures.
    """

    pixel_px: float = 2.0
    disparity_px: float = 2.0
    acceleration_m_s2: float = 0.03
    position_m_sqrt_s: float = 0.0005
    initial_velocity_m_s: float = 0.02
    maneuver_max_scale: float = 25.0
    maneuver_smoothing: float = 0.3
    maneuver_speed_m_s: float = 0.02

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"EKFNoise.{f.name} must be > 0, got {value}")
        if self.maneuver_max_scale < 1.0 or self.maneuver_smoothing > 1.0:
            raise ValueError("EKFNoise: maneuver_max_scale must be >= 1 and "
                             "maneuver_smoothing <= 1")


@dataclasses.dataclass(frozen=True)
class UpdateResult:
    """What update() did with a measurement.

    Attributes:
        accepted: the measurement corrected (or initialized) the estimate.
        reason: "initialized", "updated", "reinitialized", "non-finite", "non-positive
            disparity" or "gate" (Mahalanobis distance above the gate).
        mahalanobis_sq: squared Mahalanobis distance of the innovation (nan when not computed).
    """

    accepted: bool
    reason: str
    mahalanobis_sq: float = float("nan")


class TipEKF:
    """EKF for one tool tip; see the module docstring for the models.

    Args:
        fx, fy, cx, cy: intrinsics of the rectified left camera, px.
        baseline: distance between the optical centres, m (1.6 mm for the Tipcam).
        dt: prediction step, s (1/9 s for the paper's measurement rate).
        decay: lambda_s in (0, 1], the per-step velocity factor; None gives
            exp(-dt / velocity_time_constant).
        velocity_time_constant: s, used when decay is None.
        noise: EKFNoise.
        gate: squared Mahalanobis distance above which a measurement is rejected.
        max_gap: s without an accepted measurement after which the estimate is stale.
        reinit_after: consecutive gate rejections after which the filter restarts from the
            next measurement (a tip that really jumped, e.g. another instrument took over).
        max_lag_steps: the steps kept for delayed measurements (0: none; a measurement is
            taken as of now whatever its age).
        image_updates: a tip without disparity corrects the image position of a running
            estimate (`update_image`; EstimatorState.step) instead of being left out.
    """

    def __init__(self, fx: float, fy: float, cx: float, cy: float, baseline: float, dt: float,
                 decay: float | None = None, velocity_time_constant: float = 2.0,
                 noise: EKFNoise | None = None, gate: float = CHI2_3DOF_999,
                 max_gap: float = 1.0, reinit_after: int = 3, max_lag_steps: int = 0,
                 image_updates: bool = False) -> None:
        for name, value in (("fx", fx), ("fy", fy), ("baseline", baseline), ("dt", dt),
                            ("velocity_time_constant", velocity_time_constant),
                            ("gate", gate), ("max_gap", max_gap)):
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"TipEKF: {name} must be > 0, got {value}")
        if not (np.isfinite(cx) and np.isfinite(cy)):
            raise ValueError(f"TipEKF: cx, cy must be finite, got {cx}, {cy}")
        if decay is None:
            decay = float(np.exp(-dt / velocity_time_constant))
        if not 0.0 < decay <= 1.0:
            raise ValueError(f"TipEKF: decay must be in (0, 1], got {decay}")
        if reinit_after < 1:
            raise ValueError(f"TipEKF: reinit_after must be >= 1, got {reinit_after}")
        if not (isinstance(max_lag_steps, int | np.integer) and 0 <= max_lag_steps <= 1000):
            raise ValueError(f"TipEKF: max_lag_steps must be an integer in [0, 1000], got "
                             f"{max_lag_steps!r}")
        self.max_lag_steps = int(max_lag_steps)
        self.image_updates = bool(image_updates)
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.baseline, self.dt, self.decay = float(baseline), float(dt), float(decay)
        self.noise = noise or EKFNoise()
        self.gate, self.max_gap, self.reinit_after = float(gate), float(max_gap), reinit_after
        self.R = np.diag([self.noise.pixel_px**2, self.noise.pixel_px**2,
                          self.noise.disparity_px**2])
        # Position: a random walk for model error. Velocity: the acceleration, held over a step,
        # changes sdot^i by acceleration * dt.
        self._Q_s = np.eye(3) * self.noise.position_m_sqrt_s**2 * dt
        self._Q_v = np.eye(3) * (self.noise.acceleration_m_s2 * dt) ** 2
        self.reset()

    # -- state ---------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the tip: the next accepted measurement initializes the filter."""
        self.x = np.zeros(6)
        self.P = np.eye(6)
        self.initialized = False
        self.time_since_update = float("inf")
        self.rejected_in_a_row = 0
        self.nis = 3.0
        self.maneuver_scale = 1.0
        #: measurements accepted since the filter last (re)started: a young track may be a
        #: wrong tip taken at face value (the supervisor waits for a few before acting)
        self.accepted_since_start = 0
        self.counts = {"accepted": 0, "non-finite": 0, "non-positive disparity": 0, "gate": 0,
                       "maneuver": 0, "reinitialized": 0, "delayed": 0, "no disparity": 0,
                       "image only": 0}
        #: the last max_lag_steps predictions, oldest first: (initialized, x and P before the
        #: step, camera twist, R_ci). Arrays in it are never changed in place (shared by copies).
        self._history: list[tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def __deepcopy__(self, memo) -> TipEKF:
        # Drake copies abstract state at every update: copy the state, share the constants
        # (noise model, R, Q blocks).
        new = object.__new__(TipEKF)
        new.__dict__.update(self.__dict__)
        new.x, new.P, new.counts = self.x.copy(), self.P.copy(), dict(self.counts)
        new._history = list(self._history)
        memo[id(self)] = new
        return new

    @property
    def position(self) -> np.ndarray:
        """s^c, m (copy)."""
        return self.x[:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        """sdot^i, m/s (copy)."""
        return self.x[3:].copy()

    @property
    def covariance(self) -> np.ndarray:
        """P, 6x6 (copy)."""
        return self.P.copy()

    @property
    def stale(self) -> bool:
        """True before the first measurement and once time_since_update exceeds max_gap."""
        return not self.initialized or self.time_since_update > self.max_gap + 1e-9

    # -- models ----------------------------------------------------------------------------------

    def transition(self, x: np.ndarray, camera_twist: np.ndarray, R_ci: np.ndarray) -> np.ndarray:
        """g(x, t^c_c): the state after one step."""
        return transition(x, camera_twist[:3], camera_twist[3:], R_ci, self.dt, self.decay)

    def transition_jacobian(self, camera_twist: np.ndarray, R_ci: np.ndarray) -> np.ndarray:
        """dg/dx (6x6); d(s x w)/ds = -[w]x."""
        F = np.eye(6)
        F[:3, :3] -= self.dt * skew(camera_twist[3:])
        F[:3, 3:] = self.dt * R_ci
        F[3:, 3:] *= self.decay
        return F

    def observe(self, x: np.ndarray) -> np.ndarray:
        """h(x) = [u, v, d], px."""
        return project(x[:3], self.fx, self.fy, self.cx, self.cy, self.baseline)

    def observation_jacobian(self, x: np.ndarray) -> np.ndarray:
        """dh/dx (3x6)."""
        px, py, pz = x[:3]
        H = np.zeros((3, 6))
        H[0, 0], H[0, 2] = self.fx / pz, -px * self.fx / pz**2
        H[1, 1], H[1, 2] = self.fy / pz, -py * self.fy / pz**2
        H[2, 2] = -self.baseline * self.fx / pz**2
        return H

    def process_noise(self) -> np.ndarray:
        """Q (6x6) for one step, with the current maneuver scale on the velocity part."""
        Q = np.zeros((6, 6))
        Q[:3, :3] = self._Q_s
        Q[3:, 3:] = self._Q_v if self.maneuver_scale == 1.0 else self.maneuver_scale * self._Q_v
        return Q

    # -- filter ----------------------------------------------------------------------------------

    def predict(self, camera_twist: ArrayLike = (0.0,) * 6,
                R_ci: ArrayLike | None = None) -> None:
        """Advance one step dt. camera_twist: [v; w] of {c} in {c} (m/s, rad/s) over the step;
        R_ci: R^c_i, {i} in {c} (identity when None). Before initialization only time moves."""
        twist = as_finite_vector("camera_twist", camera_twist, 6)
        R = np.eye(3) if R_ci is None else np.asarray(R_ci, dtype=float)
        if R.shape != (3, 3) or not np.isfinite(R).all():
            raise ValueError(f"R_ci must be a finite 3x3 rotation, got shape {R.shape}")
        self.time_since_update += self.dt
        if self.max_lag_steps:
            self._history.append((self.initialized, self.x, self.P, twist, R))
            del self._history[:-self.max_lag_steps]
        self._advance(twist, R)

    def _advance(self, twist: np.ndarray, R: np.ndarray) -> None:
        if not self.initialized:
            return
        F = self.transition_jacobian(twist, R)
        self.x = self.transition(self.x, twist, R)
        self.P = F @ self.P @ F.T + self.process_noise()

    def _initialize(self, z: np.ndarray) -> None:
        s = triangulate(z, self.fx, self.fy, self.cx, self.cy, self.baseline)
        u, v, d = z
        # ds/dz of the triangulation, to carry the measurement noise into P.
        zz = s[2]
        J = np.array([
            [zz / self.fx, 0.0, -(u - self.cx) * zz / (self.fx * d)],
            [0.0, zz / self.fy, -(v - self.cy) * zz / (self.fy * d)],
            [0.0, 0.0, -zz / d],
        ])
        self.x = np.concatenate([s, np.zeros(3)])
        self.P = np.zeros((6, 6))
        self.P[:3, :3] = J @ self.R @ J.T
        self.P[3:, 3:] = np.eye(3) * self.noise.initial_velocity_m_s**2
        self.initialized = True
        self.time_since_update = 0.0
        self.rejected_in_a_row = 0
        self.accepted_since_start = 1

    def update(self, z: ArrayLike, lag_steps: int = 0) -> UpdateResult:
        """Correct with a measurement z = [u, v, d] (px) of the tip as it was `lag_steps`
        steps ago (its capture; one older than the steps kept, up to max_lag_steps, or
        lag_steps 0 is taken as of now). Never raises on bad
        data: a non-finite or non-positive-disparity measurement, or one outside the
        Mahalanobis gate, is rejected and counted, and the result says why."""
        z = np.asarray(z, dtype=float).reshape(-1)
        if z.size != 3 or not np.all(np.isfinite(z)):
            self.counts["non-finite"] += 1
            return UpdateResult(False, "non-finite")
        if z[2] <= 0.0:
            self.counts["non-positive disparity"] += 1
            return UpdateResult(False, "non-positive disparity")
        return self._update_at(z, lag_steps)

    def update_image(self, uv: ArrayLike, lag_steps: int = 0) -> UpdateResult:
        """Correct a running estimate with the tip's image point alone, uv = [u, v] (px; a
        tip whose disparity stereo could not measure): the rows u, v of the measurement
        model, gated at the filter's gate scaled to 2 degrees of freedom; depth is left to
        the prediction (its covariance grows). It cannot start, restart or keep a filter
        fresh: rejected "no disparity" before the first measurement and once stale, and
        neither the track's age (time_since_update) nor its confirmations
        (accepted_since_start) nor a gate rejection's count towards a restart change with
        it; otherwise as update."""
        uv = np.asarray(uv, dtype=float).reshape(-1)
        if uv.size != 2 or not np.all(np.isfinite(uv)):
            self.counts["non-finite"] += 1
            return UpdateResult(False, "non-finite")
        if self.stale:
            self.counts["no disparity"] += 1
            return UpdateResult(False, "no disparity")
        result = self._update_at(np.array([uv[0], uv[1], np.nan]), lag_steps)
        if result.accepted:
            self.counts["image only"] += 1
        return result

    def _update_at(self, z: np.ndarray, lag_steps: int) -> UpdateResult:
        """_update_now as of now or, with lag_steps, at the capture (then predicted again)."""
        k = int(lag_steps)
        if not 0 < k <= len(self._history):  # none, or nothing kept of that time: as of now
            return self._update_now(z)
        # Back to the capture: the state before the last k predictions; correct it there,
        # then predict again through those k steps (rewriting them for the next measurement).
        now = (self.initialized, self.x, self.P)
        replay = self._history[-k:]
        self.initialized, self.x, self.P = replay[0][:3]
        result = self._update_now(z)
        if not result.accepted:  # (a rejection changes only the counts and the gate's state)
            self.initialized, self.x, self.P = now
            return result
        self.counts["delayed"] += 1
        for j, (_, _, _, twist, R) in enumerate(replay):
            self._history[len(self._history) - k + j] = (self.initialized, self.x, self.P,
                                                         twist, R)
            self._advance(twist, R)
        return result

    def _update_now(self, z: np.ndarray) -> UpdateResult:
        """The correction with z = [u, v, d], or [u, v, NaN] (the image rows alone)."""
        rows = [0, 1, 2] if np.isfinite(z[2]) else [0, 1]
        image_only = len(rows) == 2
        if not self.initialized or self.stale:
            if image_only:  # (update_image checked this before a delayed correction too)
                self.counts["no disparity"] += 1
                return UpdateResult(False, "no disparity")
            restarted = self.initialized
            self._initialize(z)
            self.counts["accepted"] += 1
            self.counts["reinitialized"] += int(restarted)
            return UpdateResult(True, "reinitialized" if restarted else "initialized")
        gate = self.gate * (CHI2_2DOF_999 / CHI2_3DOF_999 if image_only else 1.0)
        R = self.R[np.ix_(rows, rows)]
        H = self.observation_jacobian(self.x)[rows]
        innovation = (z - self.observe(self.x))[rows]
        S = H @ self.P @ H.T + R
        m2 = float(innovation @ np.linalg.solve(S, innovation))
        # Maneuver detection: innovations larger than the model expects (their mean is 3)
        # scale the acceleration noise up for the next predictions, gated ones included.
        a = self.noise.maneuver_smoothing
        # (scaled to 3 degrees of freedom: an image-only m2 has a mean of 2)
        self.nis = (1 - a) * self.nis + a * min(m2 * 3.0 / len(rows), 10 * self.gate)
        self.maneuver_scale = float(np.clip(self.nis / 3.0, 1.0, self.noise.maneuver_max_scale))
        if m2 > gate:
            # A maneuver the model did not expect, or an outlier? Re-test with the covariance
            # of a tip that may have moved at up to maneuver_speed since the last step.
            P_m = self.P.copy()
            P_m[:3, :3] += np.eye(3) * (self.noise.maneuver_speed_m_s * self.dt) ** 2
            P_m[3:, 3:] += np.eye(3) * self.noise.maneuver_speed_m_s**2
            S_m = H @ P_m @ H.T + R
            m2_m = float(innovation @ np.linalg.solve(S_m, innovation))
            if m2_m <= gate:
                self.P, S, m2 = P_m, S_m, m2_m
                self.counts["maneuver"] += 1
        if m2 > gate:
            self.counts["gate"] += 1
            if image_only:  # (only measurements with depth count towards a restart)
                return UpdateResult(False, "gate", m2)
            self.rejected_in_a_row += 1
            if self.rejected_in_a_row >= self.reinit_after:
                self._initialize(z)
                self.counts["reinitialized"] += 1
                self.counts["accepted"] += 1
                return UpdateResult(True, "reinitialized", m2)
            return UpdateResult(False, "gate", m2)
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ innovation
        I_KH = np.eye(6) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T  # Joseph form: stays symmetric PSD
        self.counts["accepted"] += 1
        if image_only:
            # The track's age and confirmations are those of its depth: an image point alone
            # neither keeps a track fresh nor confirms it (zone C needs both).
            return UpdateResult(True, "image only", m2)
        self.time_since_update = 0.0
        self.rejected_in_a_row = 0
        self.accepted_since_start += 1
        return UpdateResult(True, "updated", m2)


def _lag_steps(age_s: float, ekf: TipEKF) -> int | None:
    """A measurement's age in the filter's steps; None where it cannot be a capture the
    filter keeps (negative, non-finite, older than its max_lag_steps; 0 without any)."""
    if not ekf.max_lag_steps:
        return 0
    if not (np.isfinite(age_s) and age_s > -0.5 * ekf.dt):
        return None
    lag = int(round(age_s / ekf.dt))
    return lag if lag <= ekf.max_lag_steps else None


#: an estimate closer to the camera than this (m) is not a tip: the filter restarts
MIN_DEPTH_M = 0.005


@dataclasses.dataclass
class EstimatorState:
    """One TipEKF per instrument side, the last frame used and what happened to the
    measurements: the tip estimator of the loop (systems.estimator) and of `endo-drake track`.

    Attributes:
        filters: side ("left", "right") -> its filter.
        last_frame: index of the last frame whose measurements were used (-1: none).
        counts: frames, measurements, accepted, rejected, no disparity, image only and
            image only rejected (of those, the ones used or refused for the image position),
            bad inputs (a
            non-finite camera motion), non-physical (an estimate at or behind the camera).
    """

    filters: dict[str, TipEKF]
    last_frame: int = -1
    counts: dict[str, int] = dataclasses.field(default_factory=lambda: {
        "frames": 0, "measurements": 0, "accepted": 0, "rejected": 0, "no disparity": 0,
        "image only": 0, "image only rejected": 0, "bad inputs": 0, "non-physical": 0,
        "age out of range": 0})

    def __deepcopy__(self, memo) -> EstimatorState:
        return EstimatorState({side: copy.deepcopy(f, memo) for side, f in self.filters.items()},
                              self.last_frame, dict(self.counts))

    def step(self, camera_twist: ArrayLike, R_ci: np.ndarray | None, frame: int,
             measurements: Mapping[str, np.ndarray | None], age_s: float = 0.0) -> None:
        """One filter step: predict every side with the camera's twist ([v; w] of {c} in {c})
        and R^c_i (None: the incision frame is the camera's); then, if `frame` is new (>= 0
        and not the last one used), correct each side named in `measurements` with its
        [u, v, d] (None, or d NaN: a tip without disparity, counted; with the filter's
        image_updates, [u, v] corrects a running estimate), captured `age_s` seconds ago (a
        filter that keeps its past steps corrects the state of that time; see
        TipEKF.update). A non-finite twist or rotation
        predicts with no camera motion and is counted; an estimate that ends at or behind the
        camera (z <= MIN_DEPTH_M) restarts its filter. Never raises on the values."""
        twist = np.asarray(camera_twist, float).reshape(-1)
        if twist.size != 6 or not np.all(np.isfinite(twist)) or (
                R_ci is not None and not np.all(np.isfinite(R_ci))):
            self.counts["bad inputs"] += 1
            twist, R_ci = np.zeros(6), None
        for ekf in self.filters.values():
            ekf.predict(twist, R_ci)
        if frame != self.last_frame and frame >= 0:
            self.last_frame = frame
            self.counts["frames"] += 1
            lags = {side: _lag_steps(age_s, ekf) for side, ekf in self.filters.items()}
            if measurements and any(lag is None for lag in lags.values()):
                self.counts["age out of range"] += 1
            for side, z in measurements.items():
                if side not in self.filters:
                    continue
                self.counts["measurements"] += 1
                ekf = self.filters[side]
                z = None if z is None else np.asarray(z, float).reshape(-1)
                if z is None or z.size != 3 or not (np.isfinite(z[2]) and z[2] > 0.0):
                    self.counts["no disparity"] += 1
                    if z is None or z.size != 3 or not ekf.image_updates or ekf.stale:
                        continue
                    ok = ekf.update_image(z[:2], lags[side] or 0).accepted
                    self.counts["image only" if ok else "image only rejected"] += 1
                    continue
                ok = ekf.update(z, lags[side] or 0).accepted
                self.counts["accepted" if ok else "rejected"] += 1
        for ekf in self.filters.values():
            if ekf.initialized and not (np.all(np.isfinite(ekf.x)) and ekf.x[2] > MIN_DEPTH_M):
                ekf.reset()  # behind (or at) the camera: not a tip; wait for a measurement
                self.counts["non-physical"] += 1

    def uncertainties(self) -> dict[str, tuple[np.ndarray, int] | None]:
        """side -> (the covariance of s^c, 3x3 m^2; measurements accepted since its filter
        last started), None before the side's first measurement."""
        return {side: (ekf.P[:3, :3].copy(), int(ekf.accepted_since_start))
                if ekf.initialized else None for side, ekf in self.filters.items()}

    def estimates(self) -> dict[str, tuple[np.ndarray, float] | None]:
        """side -> (s^c (m), seconds since its last accepted measurement), None before the
        side's first measurement."""
        return {side: (ekf.position.copy(), float(ekf.time_since_update))
                if ekf.initialized else None for side, ekf in self.filters.items()}
