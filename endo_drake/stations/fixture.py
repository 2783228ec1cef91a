"""The endoscope holder's controller in the simulated station: reference trajectory and the
soft virtual fixture with the remote centre of motion (the paper, "Configuration of the autonomous
endoscope for the study", "Comanipulation fallback").

`TipReference` integrates the servo's tip velocity v^t_t (in {t}) and roll rate into a
reference tip position in the incision frame {i}, limited to the speed limit; it follows the
actual tip in comanipulation and moves to the home pose on "go home".

`FixtureController` turns the arm state and the reference into joint torques:
gravity compensation + a Cartesian spring-damper on the tip towards the reference (the soft
fixture, 0.3 N/mm) + a stiff spring-damper pulling the shaft's line through the incision point
(the RCM, kept in every mode: it stands in for the body wall) + a torsional spring on the roll
+ light joint damping. In comanipulation only gravity compensation, damping and the RCM act, so
an external wrench moves the scope.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable, ModelInstanceIndex
from pydrake.systems.framework import BasicVector, LeafSystem
from scipy.linalg import lapack

from endo_drake.kinematics import roll_angle
from endo_drake.signals import REFERENCE
from endo_drake.supervision import StationMode

__all__ = ["FixtureController", "FixtureGains", "TipReference", "Workspace",
           "critical_damping", "damped_task_inertia", "shaft_offset", "task_inertia"]


def shaft_offset(p_T: np.ndarray, z_T: np.ndarray, p_incision: np.ndarray) -> float:
    """Where on the shaft's line (the tip's z axis; the shaft runs along -z) the point closest
    to the incision lies: its z coordinate in {t}, <= 0 (any common frame for the inputs)."""
    return min(float((np.asarray(p_incision, float) - p_T) @ z_T), 0.0)


class Workspace:
    """Where the reference tip may go, in {i}: inserted length |p| in [min_insertion,
    max_insertion] (m) and the shaft's tilt from the incision normal (z of {i}) at most
    max_tilt (rad)."""

    def __init__(self, min_insertion: float, max_insertion: float, max_tilt: float) -> None:
        if not 0.0 < min_insertion < max_insertion or not 0.0 < max_tilt < np.pi / 2:
            raise ValueError(f"Workspace: need 0 < min_insertion < max_insertion and "
                             f"0 < max_tilt < pi/2, got {min_insertion}, {max_insertion}, "
                             f"{max_tilt}")
        self.min_insertion, self.max_insertion = float(min_insertion), float(max_insertion)
        self.max_tilt = float(max_tilt)

    @classmethod
    def from_scenario(cls, scenario) -> Workspace:
        hw = scenario.hardware
        return cls(hw.min_insertion_m, hw.max_insertion_m, np.deg2rad(hw.max_tilt_deg))

    def clamp(self, p_I: np.ndarray) -> np.ndarray:
        """The point of the workspace nearest (in length and tilt) to p_I."""
        p = np.asarray(p_I, float)
        length = float(np.linalg.norm(p))
        direction = p / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
        tilt = float(np.arccos(np.clip(direction[2], -1.0, 1.0)))
        if tilt > self.max_tilt:
            across = np.hypot(direction[0], direction[1])
            azimuth = direction[:2] / across if across > 1e-12 else np.array([1.0, 0.0])
            direction = np.array([*(np.sin(self.max_tilt) * azimuth), np.cos(self.max_tilt)])
        return direction * float(np.clip(length, self.min_insertion, self.max_insertion))

    def contains(self, p_I: np.ndarray, tolerance: float = 1e-9) -> bool:
        x, y, z = (float(v) for v in p_I)
        length = math.sqrt(x * x + y * y + z * z)
        if self.min_insertion <= length <= self.max_insertion and \
                z >= length * math.cos(self.max_tilt):
            return True  # inside (the reference's every step: no clamp needed)
        return bool(np.linalg.norm(self.clamp(p_I) - np.asarray(p_I, float)) <= tolerance)


class FixtureGains:
    """Stiffnesses of the fixture: tip (N/m), RCM (N/m), roll (N m/rad); the damping of each is
    set at run time from the arm's effective inertia in that direction for `damping_ratio`
    (so the soft fixture does not overshoot whatever the arm's posture)."""

    def __init__(self, tip_stiffness: float, rcm_stiffness: float, damping_ratio: float = 1.0,
                 roll_stiffness: float = 2.0, joint_damping: float = 0.02,
                 comanipulation_damping: float = 0.5) -> None:
        self.Kt, self.Kr, self.Kroll = tip_stiffness, rcm_stiffness, roll_stiffness
        self.zeta = damping_ratio
        self.Dq, self.Dcomanip = joint_damping, comanipulation_damping


def task_inertia(J: np.ndarray, M_inv: np.ndarray) -> np.ndarray:
    """Lambda = (J M^-1 J^T)^-1 of a task Jacobian J (k x n), pseudo-inverse near singularity."""
    return np.linalg.pinv(J @ M_inv @ J.T, rcond=1e-9)


def _eigh(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and eigenvectors of a symmetric matrix: LAPACK's dsyevd called
    directly (half of np.linalg.eigh's time for 6 x 6, the fixture's every step)."""
    w, V, info = lapack.dsyevd(A)
    if info != 0:
        return np.linalg.eigh(A)  # raises LinAlgError with numpy's message
    return w, V


def damped_task_inertia(J: np.ndarray, M_inv: np.ndarray, K: np.ndarray, zeta: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """task_inertia(J, M_inv) and its critical_damping(Lam, K, zeta) from one eigen-
    decomposition of J M^-1 J^T (the fixture's every step: 40 % faster than the two).

    With J M^-1 J^T = U S U^T: Lam = U S^+ U^T (directions with S below 1e-9 of the largest
    dropped, as the pseudo-inverse does) and its square-root factor L = U S^-1/2, for which
    the modal damping is the same as for the Cholesky factor."""
    A = J @ M_inv @ J.T
    w, U = _eigh(0.5 * (A + A.T))
    keep = w > 1e-9 * max(w[-1], 0.0)
    U, w = U[:, keep], w[keep]
    Lam = (U / w) @ U.T
    s = np.sqrt(w)
    w2, V = _eigh((U.T @ K @ U) * np.outer(s, s))
    LV = (U / s) @ V
    return Lam, 2.0 * zeta * (LV * np.sqrt(np.maximum(w2, 0.0))) @ LV.T


def critical_damping(Lam: np.ndarray, K: np.ndarray, zeta: float) -> np.ndarray:
    """Damping D that gives every mode of Lam e'' + D e' + K e = 0 the damping ratio zeta
    (modal damping: with L L^T = Lam and L^-1 K L^-T = V W^2 V^T, D = 2 zeta L V W V^T L^T)."""
    L = np.linalg.cholesky(0.5 * (Lam + Lam.T) + 1e-12 * np.eye(len(Lam)))
    L_inv = np.linalg.inv(L)
    w2, V = np.linalg.eigh(L_inv @ K @ L_inv.T)
    return 2.0 * zeta * L @ (V * np.sqrt(np.clip(w2, 0.0, None))) @ V.T @ L.T


class _Kinematics:
    """Tip, shaft and incision kinematics of the arm's plant at a state."""

    def __init__(self, plant: MultibodyPlant, arm: ModelInstanceIndex, tip: Frame,
                 X_WI: RigidTransform) -> None:
        self.plant, self.arm, self.tip = plant, arm, tip
        self.context = plant.CreateDefaultContext()
        self.X_WI = X_WI
        self.p_WInc = X_WI.translation()
        self.R_WI = X_WI.rotation().matrix()
        self.world = plant.world_frame()
        joints = [plant.get_joint(j) for j in plant.GetJointIndices(arm)]
        self.columns = np.array([j.velocity_start() + k for j in joints
                                 for k in range(j.num_velocities())], dtype=int)
        self.block = np.ix_(self.columns, self.columns)  # the arm's block of the mass matrix
        # a plant of the arm alone (the fixture's control plant): every velocity is the arm's
        self.arm_only = np.array_equal(self.columns, np.arange(plant.num_velocities()))

    def set(self, x: np.ndarray) -> None:
        self.plant.SetPositionsAndVelocities(self.context, self.arm, x)

    def tip_pose(self) -> RigidTransform:
        return self.plant.CalcRelativeTransform(self.context, self.world, self.tip)

    def jacobian(self, p_TQ: np.ndarray) -> np.ndarray:
        """6 x nv spatial Jacobian (rows [w; v]) of a point fixed on the tip frame, in W,
        restricted to the arm's velocities."""
        J = self.plant.CalcJacobianSpatialVelocity(
            self.context, JacobianWrtVariable.kV, self.tip, p_TQ, self.world, self.world)
        return J[:, self.columns]


_MODES = {int(m): m for m in StationMode}
_ORIGIN = np.zeros(3)
#: the reference's entries (signals.REFERENCE), taken once: the fixture reads them at 500 Hz
_P, _V, _A = (REFERENCE.slice(f) for f in ("p_I", "v_I", "a_I"))
_P_V = REFERENCE.span("p_I", "v_I")
_ROLL, _MODE = REFERENCE.index("roll"), REFERENCE.index("mode")
assert REFERENCE.fields == ("p_I", "v_I", "a_I", "roll", "mode"), \
    "TipReference._track writes the reference as a list in this order"


class TipReference(LeafSystem):
    """Reference of the tip: position, velocity and acceleration in {i}, roll, mode.

    Inputs: tip_velocity_command (3, in {t}, m/s), roll_rate_command (1, rad/s),
    mode_command (1), tip_pose (abstract RigidTransform X_IT, the actual tip).
    Output: reference (signals.REFERENCE, 11) = [p_ref_I (3), v_ref_I (3), a_ref_I (3),
    roll_ref, mode], from state. The velocity is limited to v_max and changes by at most
    a_max (m/s^2), so the soft fixture can follow it without overshooting the speed limit;
    with a `workspace` the reference stops at its border. A command that is not finite (or
    a mode that is none) holds the reference (tracks); their count is in the Context's
    state: bad_commands(context).
    """

    #: the size of the reference (signals.REFERENCE)
    SIZE = REFERENCE.size

    def __init__(self, period: float, v_max: float, a_max: float, home_tip_I: np.ndarray,
                 home_roll: float, initial_tip_I: np.ndarray, initial_roll: float,
                 workspace: Workspace | None = None) -> None:
        super().__init__()
        self.v_max, self.a_max = float(v_max), float(a_max)
        self.workspace = workspace
        self.home, self.home_roll = np.asarray(home_tip_I, float), float(home_roll)
        self._velocity_command = self.DeclareVectorInputPort("tip_velocity_command", 3)
        self._roll_rate_command = self.DeclareVectorInputPort("roll_rate_command", 1)
        self._mode_command = self.DeclareVectorInputPort("mode_command", 1)
        self._tip_pose = self.DeclareAbstractInputPort("tip_pose",
                                                       AbstractValue.Make(RigidTransform()))
        x0 = REFERENCE.pack(p_I=initial_tip_I, v_I=np.zeros(3), a_I=np.zeros(3),
                            roll=initial_roll, mode=float(StationMode.TRACK))
        self._state = self.DeclareDiscreteState(x0)
        self._bad = self.DeclareDiscreteState(1)  # the bad commands so far
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareStateOutputPort("reference", self._state)
        self.period = period

    def bad_commands(self, context) -> int:
        """The updates whose command was not finite or whose mode was none (each held)."""
        return int(context.get_discrete_state(self._bad).get_value()[0])

    def _mode(self, context) -> StationMode | None:
        """The commanded mode; None: not a mode (a bad command, tracked)."""
        value = float(self._mode_command.Eval(context)[0])
        mode = _MODES.get(value)  # 0.0, 1.0 or 2.0 (hash(1.0) == hash(1))
        if mode is not None:
            return mode
        if not math.isfinite(value) or round(value) not in (0, 1, 2):
            return None
        return _MODES[round(value)]

    def _limited(self, ox: float, oy: float, oz: float, vx: float, vy: float, vz: float
                 ) -> tuple[float, float, float]:
        """The velocity (vx, vy, vz) capped at v_max, then moved from the last one (ox, oy, oz)
        by at most a_max per step (plain floats)."""
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > self.v_max:
            k = self.v_max / speed
            vx, vy, vz = vx * k, vy * k, vz * k
        dx, dy, dz = vx - ox, vy - oy, vz - oz
        step = self.a_max * self.period
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if n > step:
            k = step / n
            dx, dy, dz = dx * k, dy * k, dz * k
        return ox + dx, oy + dy, oz + dz

    def _limit(self, v_old: np.ndarray, v_new: np.ndarray) -> np.ndarray:
        return np.array(self._limited(*(float(c) for c in v_old), *(float(c) for c in v_new)))

    def _update(self, context, discrete_state) -> None:
        x = context.get_discrete_state(self._state).get_value()
        mode = self._mode(context)
        bad = mode is None
        if bad:
            mode = StationMode.TRACK
        p, v_old, roll = x[_P], x[_V], float(x[_ROLL])
        if mode is StationMode.COMANIPULATION:
            X_IT: RigidTransform = self._tip_pose.Eval(context)
            p, v, roll = X_IT.translation(), np.zeros(3), roll_angle(X_IT.rotation().matrix())
            v_old = v
        elif mode is StationMode.HOME:
            d = self.home - p
            dist = np.linalg.norm(d)
            # Slow down in time to stop at home: v <= sqrt(2 a d).
            speed = min(self.v_max, np.sqrt(2.0 * self.a_max * dist))
            v = self._limit(v_old, d / dist * speed if dist > 1e-9 else np.zeros(3))
            p = p + v * self.period
            roll += float(np.clip(self.home_roll - roll, -0.5 * self.period, 0.5 * self.period))
        else:
            x_new, held = self._tracked(context, x)
            discrete_state.set_value(self._state, x_new)
            if bad or held:
                discrete_state.set_value(self._bad, [
                    context.get_discrete_state(self._bad).get_value()[0] + bad + held])
            return
        x_new = np.empty(REFERENCE.size)
        x_new[_P], x_new[_V], x_new[_A] = p, v, (v - v_old) / self.period
        x_new[_ROLL], x_new[_MODE] = roll, float(mode)
        discrete_state.set_value(self._state, x_new)

    def _track(self, context, x: np.ndarray) -> list[float]:
        """The next state in mode TRACK, in plain floats (the 500 Hz path: few numpy calls),
        in REFERENCE's order."""
        return self._tracked(context, x)[0]

    def _tracked(self, context, x: np.ndarray) -> tuple[list[float], bool]:
        """_track's state, and whether the command was bad (not finite: held)."""
        px, py, pz, ox, oy, oz = x[_P_V].tolist()
        roll = float(x[_ROLL])
        vx, vy, vz = self._velocity_command.Eval(context).tolist()
        w = float(self._roll_rate_command.Eval(context)[0])
        held = not (math.isfinite(vx + vy + vz) and math.isfinite(w))
        if held:  # hold on a bad command
            vx = vy = vz = w = 0.0
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = \
            self._tip_pose.Eval(context).rotation().matrix().tolist()
        # the command in {i}, limited to v_max and to a_max from the last velocity
        vx, vy, vz = self._limited(ox, oy, oz, r00 * vx + r01 * vy + r02 * vz,
                                   r10 * vx + r11 * vy + r12 * vz,
                                   r20 * vx + r21 * vy + r22 * vz)
        T = self.period
        qx, qy, qz = px + vx * T, py + vy * T, pz + vz * T
        if self.workspace is not None and not self.workspace.contains((qx, qy, qz)):
            if self.workspace.contains((px, py, pz)):
                # the border is a wall
                qx, qy, qz = self.workspace.clamp(np.array([qx, qy, qz])).tolist()
                vx, vy, vz = (qx - px) / T, (qy - py) / T, (qz - pz) / T
            else:
                # Back into the workspace at the speed and acceleration limits: a reference
                # that comanipulation left outside (a hand pulled the scope out to 1 cm)
                # must not jump to the border in one step.
                cx, cy, cz = self.workspace.clamp(np.array([px, py, pz])).tolist()
                vx, vy, vz = self._limited(ox, oy, oz, (cx - px) / T, (cy - py) / T,
                                           (cz - pz) / T)
                qx, qy, qz = px + vx * T, py + vy * T, pz + vz * T
        # p_I, v_I, a_I, roll, mode (REFERENCE)
        return [qx, qy, qz, vx, vy, vz, (vx - ox) / T, (vy - oy) / T, (vz - oz) / T,
                roll + w * T, float(StationMode.TRACK)], held


class FixtureController(LeafSystem):
    """Joint torques of the arm from its state and the tip reference (module docstring).

    Inputs: arm_state (2n), reference (signals.REFERENCE, TipReference's) and, with
    `stiffness_input`, tip_stiffness (1, N/m: the commanded stiffness of the tip spring
    instead of the gains').
    Outputs: arm_torque (n), rcm_deviation (1, m: distance from the shaft line to the
    incision point). With `max_tip_force` (N), the tip's spring-damper force saturates there
    (the arm's peak force). With `tip_speed_limit` (m/s), a speed fence keeps the actual tip within
    it (to FENCE_MARGIN) when the reference is tracked or homed: a lagging tip is not pulled
    back to its reference faster than the limit.
    """

    #: the speed fence acts above the speed limit times (1 + this)
    FENCE_MARGIN = 0.005
    #: the share of the excess speed the fence takes away in one time step
    FENCE_GAIN = 0.5

    def __init__(self, plant: MultibodyPlant, arm: ModelInstanceIndex, tip: Frame,
                 X_WI: RigidTransform, gains: FixtureGains, time_step: float,
                 stiffness_input: bool = False, tip_speed_limit: float | None = None,
                 max_tip_force: float | None = None) -> None:
        super().__init__()
        if max_tip_force is not None and not max_tip_force > 0.0:
            raise ValueError(f"max_tip_force must be > 0 N, got {max_tip_force}")
        self.max_tip_force = None if max_tip_force is None else float(max_tip_force)
        self.tip_speed_limit = None if tip_speed_limit is None else float(tip_speed_limit)
        self.stiffness_input = stiffness_input
        self.time_step = float(time_step)
        self.kin = _Kinematics(plant, arm, tip, X_WI)
        self.gains = gains
        self.n = plant.num_velocities(arm)
        self._arm_state = self.DeclareVectorInputPort("arm_state", 2 * self.n)
        self._reference = self.DeclareVectorInputPort("reference", REFERENCE.size)
        self._tip_stiffness = (self.DeclareVectorInputPort("tip_stiffness", 1)
                               if stiffness_input else None)
        self.DeclareVectorOutputPort("arm_torque", self.n, self._torque)
        self.DeclareVectorOutputPort("rcm_deviation", 1, self._rcm_deviation)
        # the tasks' stiffnesses of the gains (fixed), comanipulation and track; a commanded
        # tip stiffness other than the gains' makes its own (_stiffness)
        self._comanipulation_stiffness = self._stiffnesses([gains.Kr, gains.Kr])
        self._track_stiffness = self._stiffnesses([gains.Kr, gains.Kr, gains.Kt, gains.Kt,
                                                   gains.Kt, gains.Kroll])

    def _shaft_point(self, X_WT: RigidTransform) -> np.ndarray:
        """The shaft's point closest to the incision, in {t} (on its z axis)."""
        s = shaft_offset(X_WT.translation(), X_WT.rotation().matrix()[:, 2], self.kin.p_WInc)
        return np.array([0.0, 0.0, s])

    def _rcm_deviation(self, context, output: BasicVector) -> None:
        self.kin.set(self._arm_state.Eval(context))
        X_WT = self.kin.tip_pose()
        p_TQ = self._shaft_point(X_WT)
        output.SetAtIndex(0, float(np.linalg.norm(X_WT @ p_TQ - self.kin.p_WInc)))

    @staticmethod
    def _stiffnesses(values: list[float]) -> tuple[np.ndarray, np.ndarray]:
        """Stiffnesses as a vector and a diagonal matrix, both read-only (shared)."""
        stiffness = np.array(values, float)
        K = np.diag(stiffness)
        stiffness.setflags(write=False)
        K.setflags(write=False)
        return stiffness, K

    def _stiffness(self, track: bool, Kt: float) -> tuple[np.ndarray, np.ndarray]:
        """The tasks' stiffnesses (N/m, N m/rad) as a vector and a diagonal matrix, for the
        tip stiffness Kt (N/m)."""
        if not track:
            return self._comanipulation_stiffness
        if Kt == self.gains.Kt:
            return self._track_stiffness
        K = self._track_stiffness[1].copy()  # (4x faster than np.diag of a new vector)
        K[2, 2] = K[3, 3] = K[4, 4] = Kt
        return K.diagonal(), K

    def _torque(self, context, output: BasicVector) -> None:
        """Task-space impedance: tasks = tip position (3), shaft across the incision (2),
        roll (1); each a spring of the given stiffness, the damping modal-critical for the
        arm's inertia in those tasks, plus the force the reference's acceleration needs."""
        x = self._arm_state.Eval(context)
        ref = self._reference.Eval(context)
        g, kin = self.gains, self.kin
        kin.set(x)
        v = x[self.n:]
        plant = kin.plant
        tau = -plant.CalcGravityGeneralizedForces(kin.context)
        M = plant.CalcMassMatrix(kin.context)
        if not kin.arm_only:
            tau, M = tau[kin.columns], M[kin.block]
        gravity = -tau
        M_inv = np.linalg.inv(M)
        X_WT = kin.tip_pose()
        R_WT, p_WT = X_WT.rotation().matrix(), X_WT.translation()
        across = R_WT[:, :2].T  # two directions across the shaft (x, y of {t}), 2 x 3
        p_TQ = self._shaft_point(X_WT)
        mode = _MODES.get(float(ref[_MODE]))
        mode = StationMode(int(round(ref[_MODE]))) if mode is None else mode
        track = mode is not StationMode.COMANIPULATION
        k = 6 if track else 2  # tasks: across the shaft (2) [, tip position (3), roll (1)]
        J = np.empty((k, self.n))
        e, e_dot, a = np.zeros((3, k))  # task error, its rate and the reference's acceleration
        Kt = g.Kt
        J[:2] = across @ kin.jacobian(p_TQ)[3:]
        e[:2] = across @ (kin.p_WInc - (R_WT @ p_TQ + p_WT))
        if track:
            R_WI = kin.R_WI
            J_T = kin.jacobian(_ORIGIN)
            roll = roll_angle(R_WI.T @ R_WT)
            J[2:5], J[5] = J_T[3:], R_WT[:, 2] @ J_T[:3]
            e[2:5] = R_WI @ ref[_P] + kin.p_WInc - p_WT
            e[5] = math.atan2(math.sin(ref[_ROLL] - roll), math.cos(ref[_ROLL] - roll))
            e_dot[2:5], a[2:5] = R_WI @ ref[_V], R_WI @ ref[_A]
            if self._tip_stiffness is not None:
                Kt = float(self._tip_stiffness.Eval(context)[0])
        stiffness, K = self._stiffness(track, Kt)
        Lam, D = damped_task_inertia(J, M_inv, K, g.zeta)
        e_dot -= J @ v
        F = stiffness * e + D @ e_dot + Lam @ a
        if track and self.max_tip_force is not None:
            # the arm's force limit at the tip (robot.peak_force_n): the tip's task force
            # saturates, in its direction
            force = math.sqrt(float(F[2:5] @ F[2:5]))
            if force > self.max_tip_force:
                F[2:5] *= self.max_tip_force / force
        tau += J.T @ F
        d = np.minimum(g.Dcomanip if mode is StationMode.COMANIPULATION else g.Dq,
                       0.5 * np.diag(M) / self.time_step)
        tau -= d * v
        if track and self.tip_speed_limit is not None:
            # The speed fence. The tip's spring pulls a tip that lags (joint damping, a turn
            # of the path, the RCM's pull) faster than its reference, which moves at the
            # speed limit at most. The tip's velocity one time step on, from these torques:
            # where it would exceed the limit, the task forces that take FENCE_GAIN of the
            # excess away in that step and leave the other tasks' velocities as they are.
            J_t = J[2:5]
            v_next = v + self.time_step * (M_inv @ (tau + gravity))
            u = J_t @ v_next
            speed = math.sqrt(float(u @ u))
            cap = self.tip_speed_limit * (1.0 + self.FENCE_MARGIN)
            if speed > cap:
                du = u * (cap / speed - 1.0) * self.FENCE_GAIN
                tau += J.T @ (Lam[:, 2:5] @ du) / self.time_step
        output.SetFromVector(tau)

