"""Named layouts of the loop's packed vectors: which entries of a vector port (or a robot link
message) mean what, so that writers and readers share one definition instead of indices.

A `VectorLayout` is an ordered list of fields, each a name and a size (its entries' names
come with it). Writers `pack` the fields (all of them, sizes checked); readers `get` one
field, or take `slice(field)` / `index(field)` once and index with it on fast paths.

    TIP_ESTIMATES     systems.estimator.TipEstimator's tip_estimates (8)
    TIP_UNCERTAINTY   its tip_uncertainty (20)
    SERVO_STATUS      systems.servo.ServoSystem's servo_status (4)
    REFERENCE         stations.fixture.TipReference's reference (11), the fixture's input
    WRENCH            applied_wrench / external_wrench (6): [torque; force]
    CAMERA_TWIST      camera_twist (6): [v; w] of {c} in {c}
    ARM_STATE         the 6-joint arm's arm_state (12) on the hardware link
    ROBOT_STATUS      the VIRTUOSE_STATUS message's values (32, stations.link)
    ROBOT_COMMAND     the VIRTUOSE_COMMAND message's values (13, stations.link)
    ANALYSIS_CAMERA   the analysis loop's camera (15, systems.analysis_loop)

Frames: {i} incision (z into the body), {t} tip, {c} camera. Pure Python + numpy (no Drake).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["ANALYSIS_CAMERA", "ARM_STATE", "CAMERA_TWIST", "REFERENCE", "ROBOT_COMMAND",
           "ROBOT_STATUS", "SERVO_STATUS", "SIDES", "TIP_ESTIMATES", "TIP_UNCERTAINTY", "WRENCH",
           "VectorLayout", "tip_estimate"]

#: the instrument sides, in the order of the per-side layouts (and of the EKFs: estimation)
SIDES = ("left", "right")


class VectorLayout:
    """A named, ordered layout of a vector's entries: field name -> size.

    `fields` is a sequence of (name, size) or (name, entry names), in the vector's order; a
    field of size 1 is a scalar. Entries are named by the given names, else `name` (size 1)
    or `name_0`, `name_1`, ... (see `names()`).
    """

    def __init__(self, name: str, fields: Sequence[tuple[str, int | Sequence[str]]]) -> None:
        self.name = name
        self._slices: dict[str, slice] = {}
        entries: list[str] = []
        start = 0
        for field, spec in fields:
            if field in self._slices:
                raise ValueError(f"{name}: field {field!r} given twice")
            if isinstance(spec, int):
                if spec < 1:
                    raise ValueError(f"{name}.{field}: size {spec}, need >= 1")
                names = [field] if spec == 1 else [f"{field}_{i}" for i in range(spec)]
            else:
                names = [str(n) for n in spec]
                if not names:
                    raise ValueError(f"{name}.{field}: no entries")
            self._slices[field] = slice(start, start + len(names))
            entries += names
            start += len(names)
        if len(set(entries)) != len(entries):
            raise ValueError(f"{name}: entry names repeat")
        self._names = tuple(entries)
        #: (field, its slice, first entry, size) in order, for pack
        self._items = tuple((f, s, s.start, s.stop - s.start) for f, s in self._slices.items())
        #: the number of entries
        self.size = start

    def __len__(self) -> int:
        return self.size

    def __contains__(self, field: object) -> bool:
        return field in self._slices

    def __repr__(self) -> str:
        inner = ", ".join(f"{f} ({s.stop - s.start})" for f, s in self._slices.items())
        return f"VectorLayout({self.name!r}: [{inner}], size {self.size})"

    @property
    def fields(self) -> tuple[str, ...]:
        """The field names, in order."""
        return tuple(self._slices)

    def names(self) -> tuple[str, ...]:
        """One name per entry, in order."""
        return self._names

    def _slice(self, field: str) -> slice:
        try:
            return self._slices[field]
        except KeyError:
            raise ValueError(f"{self.name} has no field {field!r} (fields: "
                             f"{', '.join(self._slices)})") from None

    def field_size(self, field: str) -> int:
        """The number of entries of `field`."""
        s = self._slice(field)
        return s.stop - s.start

    def slice(self, field: str) -> slice:
        """The entries of `field` (index a vector with it)."""
        return self._slice(field)

    def span(self, first: str, last: str) -> slice:
        """The entries from `first`'s to `last`'s (inclusive; `last` not before `first`)."""
        a, b = self._slice(first), self._slice(last)
        if b.start < a.start:
            raise ValueError(f"{self.name}: field {last!r} comes before {first!r}")
        return slice(a.start, b.stop)

    def index(self, field: str) -> int:
        """The entry of a size-1 field."""
        s = self._slice(field)
        if s.stop - s.start != 1:
            raise ValueError(f"{self.name}.{field} has {s.stop - s.start} entries, not 1: "
                             f"use slice()")
        return s.start

    def check(self, vector) -> np.ndarray:
        """`vector` as a float array (not copied when it is one), its size checked.

        Raises:
            ValueError: not a vector of `size` entries.
        """
        v = np.asarray(vector, float)
        if v.shape != (self.size,):
            raise ValueError(f"{self.name}: a vector of {self.size} entries expected, got "
                             f"shape {v.shape}")
        return v

    def get(self, vector, field: str) -> float | np.ndarray:
        """`field` of `vector`: a float for a size-1 field, else a new array."""
        s = self._slice(field)
        v = self.check(vector)
        return float(v[s.start]) if s.stop - s.start == 1 else v[s].copy()

    def unpack(self, vector) -> dict[str, float | np.ndarray]:
        """{field: its value (as `get`)} of `vector`."""
        v = self.check(vector)
        return {f: float(v[s.start]) if s.stop - s.start == 1 else v[s].copy()
                for f, s in self._slices.items()}

    def pack(self, **values) -> np.ndarray:
        """The vector (float) of every field's value: a number for a size-1 field, an array
        of the field's size otherwise (any shape: read row-major, e.g. a 3x3 matrix).

        Raises:
            ValueError: a field missing or unknown, or a value of the wrong size (named).
        """
        if len(values) != len(self._slices):
            self._refuse(values)
        out = np.empty(self.size)
        for field, s, start, n in self._items:
            if field not in values:
                self._refuse(values)
            value = values[field]
            if n == 1 and isinstance(value, (float, int, np.floating, np.integer)):
                out[start] = value
                continue
            array = np.asarray(value, float)
            if array.size != n:
                raise ValueError(f"{self.name}.{field}: {array.size} values, expected {n}")
            out[s] = array if array.ndim == 1 else array.ravel()
        return out

    def _refuse(self, values) -> None:
        """Raise the ValueError of pack's fields when they are not exactly the layout's."""
        unknown = [f for f in values if f not in self._slices]
        if unknown:
            raise ValueError(f"{self.name} has no field {unknown[0]!r} (fields: "
                             f"{', '.join(self._slices)})")
        missing = [f for f in self._slices if f not in values]
        raise ValueError(f"{self.name}: field{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(map(repr, missing))} missing")


def _xyz(prefix: str) -> tuple[str, str, str]:
    return f"{prefix}_x", f"{prefix}_y", f"{prefix}_z"


def _matrix(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}_{r}{c}" for r in "xyz" for c in "xyz")


TIP_ESTIMATES = VectorLayout("tip_estimates", [
    item for side in SIDES for item in ((f"s_{side}", _xyz(f"s_{side}")), (f"age_{side}", 1))])
"""The tip EKFs' estimates, per side (left, then right): s_<side> (3) = s^c, the instrument
tip in {c} (m; zeros before the first measurement); age_<side> = the time since the side's
last accepted measurement (s; systems.estimator.NEVER before the first)."""

TIP_UNCERTAINTY = VectorLayout("tip_uncertainty", [
    item for side in SIDES
    for item in ((f"cov_{side}", _matrix(f"cov_{side}")), (f"accepted_{side}", 1))])
"""The tip EKFs' uncertainty, per side (left, then right): cov_<side> (9) = the covariance of
s^c in {c}, 3x3 row-major (m^2); accepted_<side> = the measurements accepted since the side's
filter last started (a count). All zeros before the first measurement."""

SERVO_STATUS = VectorLayout("servo_status", [
    ("hybrid_weight", 1), ("image_error", 1), ("saturated", 1), ("view_solved", 1)])
"""The servo's status (servo.ServoCommand): hybrid_weight = the share of 3D IBVS in the
command (0..1: the hybrid law's w; 1 for ibvs_3d, 0 for pbvs); image_error = ||e_n||, the
norm of the normalized image error (dimensionless); saturated = 1 when the speed limit
scaled the command down, else 0; view_solved = 0 when pbvs/hybrid could not solve the view
and fell back to 3D IBVS, else 1."""

REFERENCE = VectorLayout("reference", [
    ("p_I", ("ref_x", "ref_y", "ref_z")), ("v_I", ("ref_vx", "ref_vy", "ref_vz")),
    ("a_I", ("ref_ax", "ref_ay", "ref_az")), ("roll", ("ref_roll",)), ("mode", 1)])
"""The tip's reference trajectory (stations.fixture.TipReference's output, the fixture
controller's input): p_I (3) = the tip position in {i} (m), v_I (3) its velocity (m/s), a_I
(3) its acceleration (m/s^2), both in {i}; roll = the roll about the shaft (rad); mode = the
station mode (supervision.StationMode: 0 track, 1 comanipulation, 2 home)."""

WRENCH = VectorLayout("wrench", [
    ("torque", ("torque_x", "torque_y", "torque_z")),
    ("force", ("force_x", "force_y", "force_z"))])
"""A wrench [torque; force]: torque (3, N m) and force (3, N) on the scope at its holder; in
the world frame on the simulator's applied_wrench, in {i} on the stations' external_wrench."""

CAMERA_TWIST = VectorLayout("camera_twist", [
    ("v_C", ("v_x", "v_y", "v_z")), ("w_C", ("w_x", "w_y", "w_z"))])
"""The camera's twist [v; w]: the velocity v_C (3, m/s) of the origin of {c} and the angular
velocity w_C (3, rad/s) of {c}, both in {c} (kinematics.camera_twist's order)."""

ARM_STATE = VectorLayout("arm_state", [
    ("q", tuple(f"q{i}" for i in range(1, 7))), ("v", tuple(f"v{i}" for i in range(1, 7)))])
"""The 6-joint arm's state: q (6) = joint angles (rad), v (6) = joint velocities (rad/s)."""

ROBOT_STATUS = VectorLayout("robot_status", [
    ("p_IT", _xyz("tip")), ("quat_IT", ("tip_qw", "tip_qx", "tip_qy", "tip_qz")),
    ("v_IT", ("tip_vx", "tip_vy", "tip_vz")), ("w_IT", ("tip_wx", "tip_wy", "tip_wz")),
    ("wrench_I", ("wrench_tx", "wrench_ty", "wrench_tz", "wrench_fx", "wrench_fy",
                  "wrench_fz")),
    ("q", tuple(f"q{i}" for i in range(1, 7))), ("v", tuple(f"v{i}" for i in range(1, 7))),
    ("buttons", 1)])
"""The values of a VIRTUOSE_STATUS message (their names are the message's `coord`):
p_IT (3) = the tip position in {i} (m); quat_IT (4) = R_IT as a unit quaternion (w, x, y,
z); v_IT (3) the tip velocity (m/s) and w_IT (3) its angular velocity (rad/s), in {i};
wrench_I (6) = the human's [torque (N m); force (N)] on the scope at the holder, in {i}
(WRENCH); q (6) joint angles (rad), v (6) joint velocities (rad/s); buttons = a bit mask (bit
0: the comanipulation clutch)."""

ROBOT_COMMAND = VectorLayout("robot_command", [
    ("p_ref", ("ref_x", "ref_y", "ref_z")), ("v_ref", ("ref_vx", "ref_vy", "ref_vz")),
    ("a_ref", ("ref_ax", "ref_ay", "ref_az")), ("roll_ref", ("ref_roll",)), ("stiffness", 1),
    ("mode", 1), ("hold", 1)])
"""The values of a VIRTUOSE_COMMAND message (their names are the message's `coord`):
p_ref (3, m), v_ref (3, m/s), a_ref (3, m/s^2) = the reference tip position, velocity and
acceleration in {i}; roll_ref = the reference roll (rad); stiffness = the fixture's tip
spring (N/m); mode = 0 track, 1 comanipulation, 2 home; hold = 1 while the station holds
(its status is stale), else 0."""

ANALYSIS_CAMERA = VectorLayout("analysis_camera", [
    ("v_C", ("v_x", "v_y", "v_z")), ("w_C", ("w_x", "w_y", "w_z")), ("R_ci", _matrix("R_ci"))])
"""The analysis loop's camera: the twist of {c} in {c} as CAMERA_TWIST, v_C (3, m/s) and w_C
(3, rad/s), then R_ci (9) = the rotation of {i} in {c}, 3x3 row-major."""


_S = {side: TIP_ESTIMATES.slice(f"s_{side}") for side in SIDES}
_AGE = {side: TIP_ESTIMATES.index(f"age_{side}") for side in SIDES}


def tip_estimate(vector, side: str) -> tuple[np.ndarray, float]:
    """(s^c (3, m, in {c}), age (s)) of one side ("left"/"right") of a tip_estimates
    vector (TIP_ESTIMATES)."""
    if side not in _S:
        raise ValueError(f"side must be one of {', '.join(SIDES)}, got {side!r}")
    v = TIP_ESTIMATES.check(vector)
    return v[_S[side]].copy(), float(v[_AGE[side]])
