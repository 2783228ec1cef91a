"""Delay and stiffness analysis of the loop with Drake's tools (the paper, "Configuration of the
autonomous endoscope for the study"; the paper chose 2 cm/s and 0.3 N/mm "because of the
340 ms delay").

`MakeAnalysisLoop(model, point)` builds the analysis variant (systems/analysis_loop.py) at an
operating point: the endoscope at the scenario's initial pose with the tracked tip at the goal
s* = (0, 0, z*). `linearize` gives the transition matrix A of the loop lifted to the
measurement period (Drake's `Linearize`, through AutoDiffXd): the loop is stable iff its
spectral radius is < 1. `step_response` simulates the same (nonlinear) diagram in double after
a displacement of the target.

The latency is modelled as N = round(delay / T) - 1 periods in a DiscreteTimeDelay plus the
one period every sampled loop has (the EKF's step before the servo's command): the command
acts round(delay / T) periods after the frame (3 at 340 ms and 9 Hz: 333 ms; 1 at one 60 Hz
frame).

Plants: "virtuose": the soft fixture (stiffness k, critical damping, no acceleration
feedforward: the paper's spring-damper) pulling the Virtuose arm's effective tip inertia
(3x3, from the MultibodyPlant at the initial pose) towards the reference the servo integrates;
"ideal": the ideal 4-DoF RCM plant, whose tip is the reference.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.linalg import expm

from endo_drake.estimation import TipEKF, project, triangulate
from endo_drake.scenario import Scenario
from endo_drake.servo import PointBehindCameraError, servo_command
from endo_drake.signals import ANALYSIS_CAMERA, CAMERA_TWIST
from endo_drake.stations.fixture import critical_damping, task_inertia
from endo_drake.stations.ideal import configuration, pivot_camera_twist

__all__ = ["AnalysisModel", "LoopPoint", "MakeAnalysisLoop", "damping_of", "delay_steps",
           "linearize", "max_stable_gain", "spectral_radius", "step_response"]

PLANTS = ("virtuose", "ideal")
METHODS = ("ibvs_3d", "pbvs")


@dataclasses.dataclass(frozen=True)
class LoopPoint:
    """One configuration of the loop."""

    delay_s: float = 0.34
    rate_hz: float = 9.0
    stiffness_n_per_mm: float = 0.3
    gain_per_s: float = 1.0
    method: str = "ibvs_3d"
    plant: str = "virtuose"
    estimator: str = "ekf"          # "ekf" or "none" (triangulate each measurement)
    speed_limit_m_s: float | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}, got {self.plant!r}")
        if self.estimator not in ("ekf", "none"):
            raise ValueError(f"estimator must be 'ekf' or 'none', got {self.estimator!r}")
        if not (self.delay_s >= 0 and self.rate_hz > 0 and self.stiffness_n_per_mm > 0
                and self.gain_per_s > 0):
            raise ValueError(f"LoopPoint: need delay >= 0, rate, stiffness, gain > 0: {self}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


def delay_steps(delay_s: float, rate_hz: float) -> int:
    """Periods in the DiscreteTimeDelay for a latency (module docstring)."""
    return max(0, int(round(delay_s * rate_hz)) - 1)


def tip_inertia(scenario: Scenario) -> np.ndarray:
    """The Virtuose arm's effective inertia at the tip (3x3, kg, in {i}) at the initial pose:
    (J M^-1 J^T)^-1 with J the tip's translational Jacobian over the arm's joints."""
    from endo_drake.stations.sim import MakeSimStation, incision_frame
    st = dataclasses.replace(scenario.station, render_cameras=False)
    station = MakeSimStation(dataclasses.replace(
        scenario, station=st, surgeon=dataclasses.replace(scenario.surgeon, enabled=False)))
    plant = station.GetSubsystemByName("plant")
    kin = station.GetSubsystemByName("fixture").kin  # the holder controller's arm model
    arm = plant.GetModelInstanceByName("virtuose6d")
    kin.set(plant.GetPositionsAndVelocities(plant.CreateDefaultContext(), arm))
    J = kin.jacobian(np.zeros(3))[3:]  # the tip's translational rows, in W
    M = kin.plant.CalcMassMatrix(kin.context)[kin.block]
    Lam_W = task_inertia(J, np.linalg.inv(M))
    R_IW = incision_frame(scenario).rotation().matrix().T
    return R_IW @ Lam_W @ R_IW.T


@dataclasses.dataclass
class AnalysisModel:
    """What the analysis needs from a scenario: the endoscope model, the camera (full
    resolution, px), the operating point, the EKF noise and the arm's tip inertia."""

    scenario: Scenario
    inertia: np.ndarray

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> AnalysisModel:
        return cls(scenario, tip_inertia(scenario))

    def __post_init__(self) -> None:
        sc = self.scenario
        self.model = sc.endoscope.model()
        cam = sc.camera
        f = (cam.height_px / 2.0) / math.tan(math.radians(sc.endoscope.field_of_view_deg) / 2)
        self.intrinsics = (f, f, (cam.width_px - 1) / 2.0, (cam.height_px - 1) / 2.0,
                           sc.endoscope.stereo_baseline_mm / 1000.0)
        q0 = np.asarray(sc.station.initial_q, float)
        self.roll = float(q0[3])
        self.x0 = self.model.tip_position(q0)
        self.s_star = np.array([0.0, 0.0, sc.servo.depth_target_m])
        self.target_I = (self.model.camera_pose(q0) @ np.append(self.s_star, 1.0))[:3]

    # -- the float functions the analysis systems wrap -----------------------------------------

    def camera_pose(self, x: np.ndarray) -> np.ndarray:
        return self.model.camera_pose(configuration(x, self.roll))

    def measure(self, x: np.ndarray, target_I: np.ndarray | None = None) -> np.ndarray:
        """z = (u, v, d) of the target seen from the tip at x."""
        X = self.camera_pose(x)
        p = self.target_I if target_I is None else target_I
        s = X[:3, :3].T @ (p - X[:3, 3])
        return project(s, *self.intrinsics)

    def observe(self, s: np.ndarray) -> np.ndarray:
        return project(s, *self.intrinsics)

    def triangulate(self, z: np.ndarray) -> np.ndarray:
        return np.concatenate([triangulate(z, *self.intrinsics), np.zeros(3)])

    def camera(self, state: np.ndarray) -> np.ndarray:
        """signals.ANALYSIS_CAMERA ([twist of {c} in {c} (6), R_ci (9)]) from the plant state
        [x, xdot, ...]."""
        x, xdot = state[:3], state[3:6]
        twist = pivot_camera_twist(self.model, x, xdot, self.roll)
        return ANALYSIS_CAMERA.pack(**CAMERA_TWIST.unpack(twist),
                                    R_ci=self.camera_pose(x)[:3, :3].T)

    def law(self, method: str, gain: float):
        def v_I(s: np.ndarray, x: np.ndarray) -> np.ndarray:
            q = configuration(x, self.roll)
            cmd = servo_command(method, s, self.s_star, q, self.model, gain, v_max=None)
            return self.model.tip_rotation(q) @ cmd.v
        return v_I

    def ekf(self, period: float) -> TipEKF:
        return self.scenario.estimation.tip_filter(*self.intrinsics, period)

    def steady_state_gain(self, period: float, iterations: int = 500) -> tuple[np.ndarray,
                                                                               float]:
        """(K, decay) of the EKF at the goal, from its Riccati recursion."""
        ekf = self.ekf(period)
        R_ci = self.camera_pose(self.x0)[:3, :3].T
        F = ekf.transition_jacobian(np.zeros(6), R_ci)
        x = np.concatenate([self.s_star, np.zeros(3)])
        H = ekf.observation_jacobian(x)
        Q, R = ekf.process_noise(), ekf.R
        P = np.eye(6) * 1e-6
        K = np.zeros((6, 3))
        for _ in range(iterations):
            P = F @ P @ F.T + Q
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            P = (np.eye(6) - K @ H) @ P
        return K, ekf.decay

    def plant_matrices(self, point: LoopPoint) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad, Bd, x0) of the plant lifted to the period (zero-order hold of the command)."""
        T = point.period
        I3, Z3 = np.eye(3), np.zeros((3, 3))
        if point.plant == "ideal":
            Ad = np.block([[I3, Z3], [Z3, Z3]])
            Bd = np.vstack([T * I3, I3])
            return Ad, Bd, np.concatenate([self.x0, np.zeros(3)])
        K = point.stiffness_n_per_mm * 1000.0 * I3
        D = critical_damping(self.inertia, K, self.scenario.station.damping_ratio)
        M = np.linalg.inv(self.inertia)
        Ac = np.block([[Z3, I3, Z3], [-M @ K, -M @ D, M @ K], [Z3, Z3, Z3]])
        Bc = np.vstack([Z3, M @ D, I3])
        E = expm(np.block([[Ac, Bc], [np.zeros((3, 12))]]) * T)
        return E[:9, :9], E[:9, 9:], np.concatenate([self.x0, np.zeros(3), self.x0])


def MakeAnalysisLoop(model: AnalysisModel, point: LoopPoint,
                     target_I: np.ndarray | None = None):
    """The analysis Diagram at an operating point, its state at equilibrium in the default
    context. Returns (diagram, parts) with parts naming the subsystems.

    target_I: where the tracked target is, in {i} (default: at the goal of the initial pose).
    The state starts at the equilibrium of the default target, so a moved target is a step at
    t = 0."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import DiscreteTimeDelay

    from endo_drake.systems.analysis_loop import (
        DelayCompensatedEKF,
        EstimatorGainEKF,
        LiftedPlant,
        Servo,
        VectorFunction,
    )
    T = point.period
    Ad, Bd, x0 = model.plant_matrices(point)
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", LiftedPlant(Ad, Bd, T, x0, model.camera,
                                                        point.speed_limit_m_s))
    measure = builder.AddNamedSystem("measurement", VectorFunction(
        model.measure if target_I is None else lambda x: model.measure(x, target_I), 3, 3))
    builder.Connect(plant.GetOutputPort("tip"), measure.GetInputPort("u"))
    z = measure.GetOutputPort("y")
    n = delay_steps(point.delay_s, point.rate_hz)
    z0 = model.measure(model.x0)
    if n > 0:
        delay = builder.AddNamedSystem("delay", DiscreteTimeDelay(T, n, 3))
        builder.Connect(z, delay.get_input_port())
        z = delay.get_output_port()
    if point.estimator == "ekf":
        K, decay = model.steady_state_gain(T)
        x_goal = np.concatenate([model.s_star, np.zeros(3)])
        if model.scenario.estimation.compensate_delay:  # the n periods of the delay line
            camera0 = model.camera(np.concatenate([model.x0, np.zeros(3)]))
            est = builder.AddNamedSystem("estimator", DelayCompensatedEKF(
                K, T, decay, x_goal, model.observe, n, camera0))
        else:
            est = builder.AddNamedSystem("estimator", EstimatorGainEKF(
                K, T, decay, x_goal, model.observe))
        builder.Connect(z, est.GetInputPort("z"))
        builder.Connect(plant.GetOutputPort("camera"), est.GetInputPort("camera"))
        estimate = est.GetOutputPort("estimate")
    else:
        est = builder.AddNamedSystem("estimator", VectorFunction(model.triangulate, 3, 6))
        builder.Connect(z, est.GetInputPort("u"))
        estimate = est.GetOutputPort("y")
    servo = builder.AddNamedSystem("servo", Servo(model.law(point.method, point.gain_per_s)))
    builder.Connect(estimate, servo.GetInputPort("estimate"))
    builder.Connect(plant.GetOutputPort("tip"), servo.GetInputPort("tip"))
    builder.Connect(servo.GetOutputPort("tip_velocity_I"), plant.GetInputPort("tip_velocity_I"))
    diagram = builder.Build()
    diagram.set_name("analysis_loop")
    if n > 0:  # (Drake's buffer holds the current input too: n + 1 entries)
        size = delay.CreateDefaultContext().get_discrete_state_vector().size()
        delay_state = np.tile(z0, size // 3)
    parts = {"plant": plant, "measurement": measure, "estimator": est, "servo": servo,
             "delay": delay if n > 0 else None, "delay_state": delay_state if n else None}
    return diagram, parts


def default_context(diagram, parts):
    """A context at the operating point (the delay line full of the goal's measurement)."""
    ctx = diagram.CreateDefaultContext()
    if parts["delay"] is not None:
        parts["delay"].GetMyContextFromRoot(ctx).SetDiscreteState(parts["delay_state"])
    return ctx


def linearize(diagram, parts) -> np.ndarray:
    """A of x[k+1] = A x[k] at the operating point: the diagram converted to AutoDiffXd and
    its unique periodic discrete update differentiated with respect to all its discrete
    state (Drake's Linearize takes one discrete state group only; the loop has several)."""
    from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff
    ctx = default_context(diagram, parts)
    ad = diagram.ToAutoDiffXd()
    ctx_ad = ad.CreateDefaultContext()
    ctx_ad.SetTimeStateAndParametersFrom(ctx)
    state = ctx.get_discrete_state()
    sizes = [state.get_vector(i).size() for i in range(state.num_groups())]
    x0 = np.concatenate([state.get_vector(i).CopyToVector() for i in range(len(sizes))])
    x_ad = InitializeAutoDiff(x0)[:, 0]
    start = 0
    for i, n in enumerate(sizes):
        ctx_ad.SetDiscreteState(i, x_ad[start:start + n])
        start += n
    nxt = ad.EvalUniquePeriodicDiscreteUpdate(ctx_ad)
    x1 = np.concatenate([nxt.get_vector(i).CopyToVector() for i in range(len(sizes))])
    return ExtractGradient(x1)


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def damping_of(A: np.ndarray, period: float) -> float:
    """Damping ratio of the dominant (largest |lambda|) mode of the discrete-time A."""
    lam = np.linalg.eigvals(A)
    z = lam[np.argmax(np.abs(lam))]
    if abs(z) < 1e-12:
        return 1.0
    s = np.log(complex(z)) / period
    return float(-s.real / abs(s)) if abs(s) > 0 else 1.0


def max_stable_gain(model: AnalysisModel, point: LoopPoint, lo: float = 0.01,
                    hi: float = 50.0, tolerance: float = 0.01) -> float:
    """The largest servo gain (1/s) with spectral radius < 1 (bisection; 0 if none)."""
    def stable(g: float) -> bool:
        d, p = MakeAnalysisLoop(model, dataclasses.replace(point, gain_per_s=g))
        return spectral_radius(linearize(d, p)) < 1.0
    if not stable(lo):
        return 0.0
    if stable(hi):
        return hi
    while hi / lo > 1.0 + tolerance:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


# What a step response that diverges raises: the servo's input point (the target, or the
# estimate of it) went behind the camera. (A view no pose reaches is not an error there:
# servo_command falls back to 3D IBVS.) Any other error is a fault and propagates.
_DIVERGED = (PointBehindCameraError,)


def step_response(model: AnalysisModel, point: LoopPoint, offset_m=(0.02, 0.0, 0.0),
                  duration: float = 20.0) -> dict:
    """Simulate the (nonlinear) analysis loop after the target jumps by offset_m (in {c} of
    the initial pose). Returns the times, the error ||s - s*|| (m) of the measured target,
    the overshoot (largest rebound of the error after its first minimum, as a fraction of the
    initial error), the settling time (to 2 % of the initial error), the time at the speed
    limit, and whether it converged."""
    from pydrake.systems.analysis import Simulator
    R_IC = model.camera_pose(model.x0)[:3, :3]
    target = model.target_I + R_IC @ np.asarray(offset_m, float)
    diagram, parts = MakeAnalysisLoop(model, point, target)
    ctx = default_context(diagram, parts)
    sim = Simulator(diagram, ctx)
    plant = parts["plant"]
    servo = parts["servo"]
    T = point.period
    times, errors, saturated = [], [], []
    steps = int(round(duration / T))
    diverged = False
    for k in range(steps + 1):
        try:
            sim.AdvanceTo(k * T)
        except _DIVERGED:  # the target left the view: it diverged
            diverged = True
            break
        pctx = plant.GetMyContextFromRoot(sim.get_context())
        x = np.asarray(pctx.get_discrete_state_vector().CopyToVector())[:3]
        X = model.camera_pose(x)
        s = X[:3, :3].T @ (target - X[:3, 3])
        e = float(np.linalg.norm(s - model.s_star))
        times.append(k * T)
        errors.append(e if np.isfinite(e) else float("inf"))
        if not np.isfinite(e) or e > 0.2 or s[2] <= 0.0:
            diverged = True
            break
        try:
            v = servo.GetOutputPort("tip_velocity_I").Eval(
                servo.GetMyContextFromRoot(sim.get_context()))
        except _DIVERGED:  # the estimate (the servo's input) left the view: it diverged
            diverged = True
            break
        saturated.append(point.speed_limit_m_s is not None
                         and float(np.linalg.norm(v)) > point.speed_limit_m_s)
    errors_a = np.array(errors)
    e0 = errors_a[0] if errors_a[0] > 0 else 1.0
    settled = np.nonzero(errors_a > 0.02 * e0)[0]
    settling = float(times[settled[-1] + 1]) if settled.size and settled[-1] + 1 < len(times) \
        else (0.0 if not settled.size else float("inf"))
    # Overshoot: how far the error comes back up after its first minimum (sign-free error).
    first_min = int(np.argmax(np.diff(errors_a) > 0)) if np.any(np.diff(errors_a) > 0) else -1
    overshoot = float(errors_a[first_min:].max() / e0) if first_min > 0 else 0.0
    return {"t": times, "error_m": errors, "settling_time_s": settling,
            "overshoot": overshoot,
            "saturation_time_s": float(sum(saturated) * T),
            "final_error_m": float(errors_a[-1]), "diverged": diverged,
            "converged": bool(not diverged and errors_a[-1] < 0.02 * e0)}
