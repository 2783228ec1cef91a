"""The analysis variant of the closed loop: vector ports only, one discrete rate, convertible to
AutoDiffXd so that Drake's `Linearize` gives the loop's transition matrix.

    plant (lifted to the measurement period) -> measurement model (projection + disparity of
    the tracked tip) -> DiscreteTimeDelay (the latency, in periods) -> tip EKF (steady-state
    gain; with estimation.compensate_delay, DelayCompensatedEKF) -> servo (3D IBVS or PBVS,
    the project's own laws) -> plant

Everything runs at the measurement period T: the plant's continuous dynamics (the soft fixture
pulling the arm's effective tip inertia towards the reference the servo integrates, or the ideal
RCM plant whose tip is the reference) are integrated exactly over one period with the servo's
command held (zero-order hold), which is what "lifting the loop to one sampling period" means
here; so Drake's Linearize needs no multi-rate handling.

Functions of the project's float code (kinematics, servo laws) enter the AutoDiffXd
instantiation through `autodiff_apply`: the value is the float function's, the derivatives are
its central-difference Jacobian chained with the input's derivatives.

Frames: {i} incision, {t} tip, {c} camera; the tip position x is in {i} (m); s^c in {c} (m);
z = (u, v, d) in px.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydrake.autodiffutils import AutoDiffXd
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from endo_drake.estimation import transition
from endo_drake.signals import ANALYSIS_CAMERA

__all__ = ["DelayCompensatedEKF", "EstimatorGainEKF", "LiftedPlant", "Servo", "VectorFunction",
           "autodiff_apply", "numerical_jacobian"]


#: double and AutoDiffXd (the float code inside has no symbolic form)
SCALARS = [float, AutoDiffXd]
#: the camera input's entries (signals.ANALYSIS_CAMERA)
_V_C, _W_C, _R_CI = (ANALYSIS_CAMERA.slice(f) for f in ("v_C", "w_C", "R_ci"))


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray,
                       h: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian of f at x (float)."""
    x = np.asarray(x, float)
    y0 = np.asarray(f(x), float)
    J = np.zeros((y0.size, x.size))
    for j in range(x.size):
        step = h * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += step
        xm[j] -= step
        J[:, j] = (np.asarray(f(xp), float) - np.asarray(f(xm), float)) / (2 * step)
    return J


def autodiff_apply(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray) -> np.ndarray:
    """f(x) for float x, or for AutoDiffXd x its value with derivatives J(x) dx/dp."""
    x = np.asarray(x)
    if x.dtype != object:
        return np.asarray(f(x.astype(float)), float)
    value = np.array([xi.value() for xi in x])
    y = np.asarray(f(value), float)
    derivs = [xi.derivatives() for xi in x]
    k = max((d.size for d in derivs), default=0)
    if k == 0:
        return np.array([AutoDiffXd(v) for v in y], dtype=object)
    D = np.array([d if d.size == k else np.zeros(k) for d in derivs])
    dy = numerical_jacobian(f, value) @ D
    return np.array([AutoDiffXd(y[i], dy[i]) for i in range(y.size)], dtype=object)


def _vector(context, port) -> np.ndarray:
    return np.asarray(port.Eval(context))


@TemplateSystem.define("LiftedPlant_", T_list=SCALARS)
def LiftedPlant_(T):
    """x[k+1] = Ad x[k] + Bd u[k], u the commanded tip velocity in {i} (saturated to v_max
    when given); outputs `tip` (the tip position, rows `position_rows` of the state) and
    `state` (all of it). `camera` (signals.ANALYSIS_CAMERA, 15) = [twist of {c} in {c} (6),
    R_ci (9)] from `camera_of(state)`."""

    class Impl(LeafSystem_[T]):
        def _construct(self, Ad, Bd, period, x0, camera_of, v_max=None, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.Ad, self.Bd = np.asarray(Ad, float), np.asarray(Bd, float)
            self.period, self.x0, self.v_max = float(period), np.asarray(x0, float), v_max
            self.camera_of = camera_of
            n = self.Ad.shape[0]
            self._u = self.DeclareVectorInputPort("tip_velocity_I", 3)
            state = self.DeclareDiscreteState(self.x0)
            self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
            self.DeclareStateOutputPort("state", state)
            self.DeclareVectorOutputPort("tip", 3, self._tip,
                                         prerequisites_of_calc={self.xd_ticket()})
            self.DeclareVectorOutputPort("camera", ANALYSIS_CAMERA.size, self._camera,
                                         prerequisites_of_calc={self.xd_ticket()})
            self.n = n

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.Ad, other.Bd, other.period, other.x0, other.camera_of,
                            other.v_max, converter=converter)

        def _update(self, context, discrete_state):
            x = np.asarray(context.get_discrete_state_vector().CopyToVector())
            u = _vector(context, self._u)
            if self.v_max is not None:
                speed = np.sqrt(sum(ui * ui for ui in u))
                value = speed.value() if isinstance(speed, AutoDiffXd) else float(speed)
                if value > self.v_max:
                    u = u * (self.v_max / speed)
            discrete_state.get_mutable_vector().SetFromVector(self.Ad @ x + self.Bd @ u)

        def _tip(self, context, output):
            output.SetFromVector(np.asarray(context.get_discrete_state_vector()
                                            .CopyToVector())[:3])

        def _camera(self, context, output):
            x = np.asarray(context.get_discrete_state_vector().CopyToVector())
            output.SetFromVector(autodiff_apply(self.camera_of, x))

    return Impl


@TemplateSystem.define("VectorFunction_", T_list=SCALARS)
def VectorFunction_(T):
    """u (n_in) -> y (n_out) = f(u), a float function of the project's code (e.g. the
    measurement model x -> z = (u, v, d), or the triangulation z -> s^c)."""

    class Impl(LeafSystem_[T]):
        def _construct(self, f, n_in, n_out, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.f, self.n_in, self.n_out = f, n_in, n_out
            self._u = self.DeclareVectorInputPort("u", n_in)
            self.DeclareVectorOutputPort("y", n_out, self._calc)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.f, other.n_in, other.n_out, converter=converter)

        def _calc(self, context, output):
            output.SetFromVector(autodiff_apply(self.f, _vector(context, self._u)))

    return Impl


@TemplateSystem.define("EstimatorGainEKF_", T_list=SCALARS)
def EstimatorGainEKF_(T):
    """The tip EKF with a fixed (steady-state) gain K (6x3): state [s^c (3), sdot^i (3)];
    inputs z (3, px) and camera (signals.ANALYSIS_CAMERA: [twist (6), R_ci (9)]). Each
    period: predict with the EKF's transition (estimation.TipEKF.transition), correct with
    K (z - h(x)). Output `estimate` (6) from state. `observe(x)` is h."""

    class Impl(LeafSystem_[T]):
        def _construct(self, K, period, decay, x0, observe, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.K, self.period, self.decay = np.asarray(K, float), float(period), float(decay)
            self.x0, self.observe = np.asarray(x0, float), observe
            self._z = self.DeclareVectorInputPort("z", 3)
            self._camera = self.DeclareVectorInputPort("camera", ANALYSIS_CAMERA.size)
            state = self.DeclareDiscreteState(self.x0)
            self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
            self.DeclareStateOutputPort("estimate", state)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.K, other.period, other.decay, other.x0, other.observe,
                            converter=converter)

        def _update(self, context, discrete_state):
            x = np.asarray(context.get_discrete_state_vector().CopyToVector())
            cam = _vector(context, self._camera)
            x_pred = _transition(x, cam, self.period, self.decay)
            z = _vector(context, self._z)
            innovation = z - autodiff_apply(self.observe, x_pred[:3])
            discrete_state.get_mutable_vector().SetFromVector(x_pred + self.K @ innovation)

    return Impl


def _transition(x, cam, period: float, decay: float):
    """estimation.transition (the TipEKF's model) with cam = signals.ANALYSIS_CAMERA."""
    return transition(x, cam[_V_C], cam[_W_C], cam[_R_CI].reshape(3, 3), period, decay)


@TemplateSystem.define("DelayCompensatedEKF_", T_list=SCALARS)
def DelayCompensatedEKF_(T):
    """EstimatorGainEKF taking each measurement at its capture (estimation.compensate_delay):
    the measurement that arrives comes through `lag` periods of DiscreteTimeDelay. State
    [x_c (6): the estimate of the capture time; the camera inputs of the last `lag` periods,
    oldest first (lag x 15)]. Each period: predict x_c one period with the camera input of
    the capture's period (the oldest kept, or the current one when lag is 0), correct it
    with K (z - h), keep the current input. Output `estimate` (6): x_c predicted through the
    kept inputs to now, where EstimatorGainEKF's state stands (lag 0: the same filter)."""

    class Impl(LeafSystem_[T]):
        def _construct(self, K, period, decay, x0, observe, lag, camera0, converter=None):
            LeafSystem_[T].__init__(self, converter)
            if int(lag) < 0:
                raise ValueError(f"DelayCompensatedEKF: lag must be >= 0 periods, got {lag}")
            self.K, self.period, self.decay = np.asarray(K, float), float(period), float(decay)
            self.x0, self.observe, self.lag = np.asarray(x0, float), observe, int(lag)
            self.camera0 = np.asarray(camera0, float)
            self._z = self.DeclareVectorInputPort("z", 3)
            self._camera = self.DeclareVectorInputPort("camera", ANALYSIS_CAMERA.size)
            self.DeclareDiscreteState(np.concatenate([self.x0, np.tile(self.camera0,
                                                                       self.lag)]))
            self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
            self.DeclareVectorOutputPort(
                "estimate", 6, self._estimate,
                prerequisites_of_calc={self.all_state_ticket()})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.K, other.period, other.decay, other.x0, other.observe,
                            other.lag, other.camera0, converter=converter)

        def _cameras(self, state):
            return state[6:].reshape(self.lag, ANALYSIS_CAMERA.size)

        def _update(self, context, discrete_state):
            state = np.asarray(context.get_discrete_state_vector().CopyToVector())
            kept = list(self._cameras(state)) + [_vector(context, self._camera)]
            x_pred = _transition(state[:6], kept[0], self.period, self.decay)
            innovation = _vector(context, self._z) - autodiff_apply(self.observe, x_pred[:3])
            x_c = x_pred + self.K @ innovation
            discrete_state.get_mutable_vector().SetFromVector(
                np.concatenate([x_c, *kept[1:]]))

        def _estimate(self, context, output):
            state = np.asarray(context.get_discrete_state_vector().CopyToVector())
            x = state[:6]
            for cam in self._cameras(state):
                x = _transition(x, cam, self.period, self.decay)
            output.SetFromVector(x)

    return Impl


@TemplateSystem.define("Servo_", T_list=SCALARS)
def Servo_(T):
    """estimate (6, [s^c, sdot]) and tip (3, x in {i}) -> tip_velocity_I (3): `law(s, x)`,
    the servo's tip velocity in {i} (no speed limit: the plant applies it)."""

    class Impl(LeafSystem_[T]):
        def _construct(self, law, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.law = law
            self._estimate = self.DeclareVectorInputPort("estimate", 6)
            self._tip = self.DeclareVectorInputPort("tip", 3)
            self.DeclareVectorOutputPort("tip_velocity_I", 3, self._calc)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.law, converter=converter)

        def _calc(self, context, output):
            s = _vector(context, self._estimate)[:3]
            x = _vector(context, self._tip)
            output.SetFromVector(autodiff_apply(lambda y: self.law(y[:3], y[3:]),
                                                np.concatenate([s, x])))

    return Impl


LiftedPlant = LiftedPlant_[None]
VectorFunction = VectorFunction_[None]
EstimatorGainEKF = EstimatorGainEKF_[None]
DelayCompensatedEKF = DelayCompensatedEKF_[None]
Servo = Servo_[None]
