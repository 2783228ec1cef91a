"""signals: the named layouts of the packed vector ports, and that each matches the ports of
the systems that write and read it."""

import subprocess
import sys

import numpy as np
import pytest

from endo_drake.signals import (
    ANALYSIS_CAMERA,
    ARM_STATE,
    CAMERA_TWIST,
    REFERENCE,
    ROBOT_COMMAND,
    ROBOT_STATUS,
    SERVO_STATUS,
    TIP_ESTIMATES,
    TIP_UNCERTAINTY,
    WRENCH,
    VectorLayout,
    tip_estimate,
)

LAYOUTS = [TIP_ESTIMATES, TIP_UNCERTAINTY, SERVO_STATUS, REFERENCE, WRENCH, CAMERA_TWIST,
           ARM_STATE, ROBOT_STATUS, ROBOT_COMMAND, ANALYSIS_CAMERA]


def _values(layout: VectorLayout, rng) -> dict:
    return {f: (float(rng.normal()) if layout.field_size(f) == 1
                else rng.normal(size=layout.field_size(f))) for f in layout.fields}


# -- VectorLayout -----------------------------------------------------------------------------

def test_pack_get_round_trip():
    layout = VectorLayout("demo", [("p", ("x", "y", "z")), ("age", 1), ("P", 4)])
    assert layout.size == len(layout) == 8 and layout.fields == ("p", "age", "P")
    assert layout.names() == ("x", "y", "z", "age", "P_0", "P_1", "P_2", "P_3")
    v = layout.pack(p=[1.0, 2.0, 3.0], age=4, P=np.array([[5.0, 6.0], [7.0, 8.0]]))
    np.testing.assert_array_equal(v, np.arange(1.0, 9.0))  # the matrix row-major
    assert v.dtype == float
    got = layout.get(v, "p")
    np.testing.assert_array_equal(got, [1.0, 2.0, 3.0])
    got[0] = 99.0  # a copy: the vector is unchanged
    assert v[0] == 1.0
    assert layout.get(v, "age") == 4.0 and isinstance(layout.get(v, "age"), float)
    assert layout.slice("P") == slice(4, 8) and layout.index("age") == 3
    assert layout.span("age", "P") == slice(3, 8)
    assert layout.field_size("p") == 3 and "age" in layout and "q" not in layout
    unpacked = layout.unpack(v)
    assert list(unpacked) == ["p", "age", "P"] and unpacked["age"] == 4.0
    np.testing.assert_array_equal(layout.pack(**unpacked), v)
    assert "demo" in repr(layout) and "age (1)" in repr(layout)


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda layout: layout.name)
def test_every_layout_round_trips_and_names_each_entry(layout):
    values = _values(layout, np.random.default_rng(0))
    v = layout.pack(**values)
    assert v.shape == (layout.size,)
    for field, value in values.items():
        np.testing.assert_array_equal(layout.get(v, field), value)
        np.testing.assert_array_equal(v[layout.slice(field)], np.ravel(value))
    assert len(layout.names()) == layout.size == len(set(layout.names()))
    assert sum(layout.field_size(f) for f in layout.fields) == layout.size


def test_pack_refuses_missing_unknown_and_wrong_size_fields():
    layout = VectorLayout("demo", [("p", 3), ("age", 1)])
    with pytest.raises(ValueError, match=r"demo: field 'age' missing"):
        layout.pack(p=np.zeros(3))
    with pytest.raises(ValueError, match=r"demo has no field 'q'"):
        layout.pack(p=np.zeros(3), age=1.0, q=2.0)
    with pytest.raises(ValueError, match=r"demo has no field 'q'"):
        layout.pack(p=np.zeros(3), q=2.0)  # as many fields, one of them wrong
    with pytest.raises(ValueError, match=r"demo\.p: 2 values, expected 3"):
        layout.pack(p=[1.0, 2.0], age=1.0)
    with pytest.raises(ValueError, match=r"demo\.age: 2 values, expected 1"):
        layout.pack(p=np.zeros(3), age=[1.0, 2.0])
    np.testing.assert_array_equal(layout.pack(p=np.zeros(3), age=np.array([5.0])),
                                  [0, 0, 0, 5])


def test_unknown_fields_and_wrong_vectors_are_refused():
    layout = VectorLayout("demo", [("p", 3), ("age", 1)])
    for call in (lambda: layout.slice("q"), lambda: layout.get(np.zeros(4), "q"),
                 lambda: layout.index("q"), lambda: layout.field_size("q")):
        with pytest.raises(ValueError, match=r"demo has no field 'q' \(fields: p, age\)"):
            call()
    with pytest.raises(ValueError, match=r"demo\.p has 3 entries, not 1"):
        layout.index("p")
    with pytest.raises(ValueError, match="a vector of 4 entries expected, got shape"):
        layout.get(np.zeros(5), "p")
    with pytest.raises(ValueError, match="'p' comes before 'age'"):
        layout.span("age", "p")
    with pytest.raises(ValueError, match="given twice"):
        VectorLayout("bad", [("a", 1), ("a", 2)])
    with pytest.raises(ValueError, match="size 0"):
        VectorLayout("bad", [("a", 0)])
    with pytest.raises(ValueError, match="entry names repeat"):
        VectorLayout("bad", [("a", ("x",)), ("b", ("x",))])


def test_the_layouts_keep_the_ports_entry_order():
    # the orders the ports had before they were named (the wire format of the link too)
    assert TIP_ESTIMATES.fields == ("s_left", "age_left", "s_right", "age_right")
    assert [TIP_ESTIMATES.slice(f) for f in TIP_ESTIMATES.fields] == [
        slice(0, 3), slice(3, 4), slice(4, 7), slice(7, 8)]
    assert TIP_UNCERTAINTY.fields == ("cov_left", "accepted_left", "cov_right",
                                      "accepted_right")
    assert TIP_UNCERTAINTY.size == 20 and TIP_UNCERTAINTY.index("accepted_right") == 19
    assert SERVO_STATUS.fields == ("hybrid_weight", "image_error", "saturated", "view_solved")
    assert REFERENCE.fields == ("p_I", "v_I", "a_I", "roll", "mode") and REFERENCE.size == 11
    assert REFERENCE.index("roll") == 9 and REFERENCE.index("mode") == 10
    assert WRENCH.slice("torque") == slice(0, 3) and WRENCH.slice("force") == slice(3, 6)
    assert ROBOT_STATUS.names() == (
        "tip_x", "tip_y", "tip_z", "tip_qw", "tip_qx", "tip_qy", "tip_qz",
        "tip_vx", "tip_vy", "tip_vz", "tip_wx", "tip_wy", "tip_wz",
        "wrench_tx", "wrench_ty", "wrench_tz", "wrench_fx", "wrench_fy", "wrench_fz",
        *(f"q{i}" for i in range(1, 7)), *(f"v{i}" for i in range(1, 7)), "buttons")
    assert ROBOT_COMMAND.names() == (
        "ref_x", "ref_y", "ref_z", "ref_vx", "ref_vy", "ref_vz", "ref_ax", "ref_ay", "ref_az",
        "ref_roll", "stiffness", "mode", "hold")
    assert REFERENCE.names() == ROBOT_COMMAND.names()[:10] + ("mode",)
    assert ANALYSIS_CAMERA.names()[:CAMERA_TWIST.size] == CAMERA_TWIST.names()


def test_tip_estimate_of_a_side():
    v = TIP_ESTIMATES.pack(s_left=[1.0, 2.0, 3.0], age_left=0.5, s_right=[4.0, 5.0, 6.0],
                           age_right=1e9)
    s, age = tip_estimate(v, "right")
    np.testing.assert_array_equal(s, [4.0, 5.0, 6.0])
    assert age == 1e9
    np.testing.assert_array_equal(tip_estimate(v, "left")[0], v[:3])
    with pytest.raises(ValueError, match="side must be one of left, right"):
        tip_estimate(v, "middle")


def test_signals_needs_no_drake():
    code = ("import sys, endo_drake.signals, endo_drake.report; "
            "sys.exit(any(m.startswith('pydrake') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_the_estimator_helpers_read_the_layouts():
    from endo_drake.estimation import SIDES
    from endo_drake.signals import SIDES as LAYOUT_SIDES
    from endo_drake.systems.estimator import (
        UNCERTAINTY_SIZE,
        unpack_estimates,
        unpack_uncertainty,
    )
    assert LAYOUT_SIDES == SIDES and UNCERTAINTY_SIZE == TIP_UNCERTAINTY.size
    est = unpack_estimates(np.arange(8.0))
    np.testing.assert_array_equal(est["left"][0], [0, 1, 2])
    assert est["left"][1] == 3.0 and est["right"][1] == 7.0
    u = np.zeros(20)
    u[TIP_UNCERTAINTY.slice("cov_right")] = np.arange(9.0)
    u[TIP_UNCERTAINTY.index("accepted_right")] = 4.0
    P, accepted = unpack_uncertainty(u)["right"]
    np.testing.assert_array_equal(P, np.arange(9.0).reshape(3, 3))
    assert accepted == 4 and unpack_uncertainty(u)["left"][1] == 0


# -- the layouts against the systems' ports ----------------------------------------------------

def _size(system, kind: str, name: str) -> int:
    port = system.GetInputPort(name) if kind == "in" else system.GetOutputPort(name)
    return port.size()


@pytest.fixture(scope="module")
def scenario():
    from endo_drake.scenario import load_scenario
    return load_scenario("default", overrides={"station.render_cameras": False})


def test_controller_ports_match_the_layouts(scenario):
    from endo_drake.diagram import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, MakeController
    from endo_drake.systems.recorder import LoopRecorder
    controller = MakeController(scenario, oracle="oracle-3d")
    assert _size(controller, "out", "tip_estimates") == TIP_ESTIMATES.size
    assert _size(controller, "out", "servo_status") == SERVO_STATUS.size
    assert _size(controller, "in", "external_wrench") == WRENCH.size
    assert _size(controller, "in", "camera_twist") == CAMERA_TWIST.size
    assert CONTROLLER_OUTPUTS["tip_estimates"] == TIP_ESTIMATES.size
    assert CONTROLLER_OUTPUTS["servo_status"] == SERVO_STATUS.size
    assert CONTROLLER_INPUTS["external_wrench"] == WRENCH.size
    estimator = controller.GetSubsystemByName("estimator")
    supervisor = controller.GetSubsystemByName("supervisor")
    assert _size(estimator, "out", "tip_uncertainty") == TIP_UNCERTAINTY.size
    assert _size(supervisor, "in", "tip_estimates") == TIP_ESTIMATES.size
    assert _size(supervisor, "in", "tip_uncertainty") == TIP_UNCERTAINTY.size
    recorder = LoopRecorder(50.0, 0.1, 0.002, scenario.supervisor_config())
    assert _size(recorder, "in", "tip_estimates") == TIP_ESTIMATES.size
    # the servo's status before its first step: not moving, the view solved
    servo = controller.GetSubsystemByName("servo")
    status = servo.GetOutputPort("servo_status").Eval(
        servo.GetMyContextFromRoot(controller.CreateDefaultContext()))
    assert SERVO_STATUS.unpack(status) == {"hybrid_weight": 0.0, "image_error": 0.0,
                                           "saturated": 0.0, "view_solved": 1.0}


def test_station_and_link_ports_match_the_layouts(scenario):
    from pydrake.lcm import DrakeLcm

    from endo_drake.stations.fixture import TipReference
    from endo_drake.stations.hardware import MakeHardwareStation
    from endo_drake.stations.ideal import IdealEndoscope
    from endo_drake.stations.sim_driver import MakeSimDriver
    assert TipReference.SIZE == REFERENCE.size
    lcm = DrakeLcm("memq://")
    hardware = MakeHardwareStation(scenario, lcm)
    assert _size(hardware, "out", "reference") == REFERENCE.size
    assert _size(hardware, "out", "arm_state") == ARM_STATE.size
    assert _size(hardware, "out", "external_wrench") == WRENCH.size
    assert _size(hardware, "out", "camera_twist") == CAMERA_TWIST.size
    assert _size(hardware.GetSubsystemByName("command_sender"), "in",
                 "reference") == REFERENCE.size
    driver = MakeSimDriver(scenario, lcm)
    assert _size(driver.GetSubsystemByName("command_receiver"), "out",
                 "reference") == REFERENCE.size
    station = driver.GetSubsystemByName("sim_station")  # reference_input=True
    assert _size(station, "in", "reference") == REFERENCE.size
    assert _size(station.GetSubsystemByName("fixture"), "in", "reference") == REFERENCE.size
    assert _size(station, "in", "applied_wrench") == WRENCH.size
    assert _size(station, "out", "external_wrench") == WRENCH.size
    assert _size(station, "out", "arm_state") == ARM_STATE.size
    encoder = driver.GetSubsystemByName("status_encoder")
    for name, layout in (("arm_state", ARM_STATE), ("external_wrench", WRENCH),
                         ("camera_twist", CAMERA_TWIST)):
        assert _size(encoder, "in", name) == layout.size
    scope = IdealEndoscope(scenario.endoscope.model())
    assert _size(scope, "in", "reference") == REFERENCE.size


def test_the_reference_writers_follow_the_layout():
    from pydrake.math import RigidTransform

    from endo_drake.stations.fixture import TipReference
    from endo_drake.stations.link import RobotCommand
    from endo_drake.supervision import StationMode
    p0, T = np.array([0.0, 0.01, 0.08]), 0.002
    ref = TipReference(T, 0.02, 0.1, p0, 0.0, p0, 0.3)
    ctx = ref.CreateDefaultContext()
    x0 = ctx.get_discrete_state(0).get_value().copy()
    np.testing.assert_array_equal(REFERENCE.get(x0, "p_I"), p0)
    assert REFERENCE.get(x0, "roll") == 0.3 and REFERENCE.get(x0, "mode") == StationMode.TRACK
    ref.GetInputPort("tip_velocity_command").FixValue(ctx, [0.0, 0.0, 0.01])
    ref.GetInputPort("roll_rate_command").FixValue(ctx, [0.5])
    ref.GetInputPort("mode_command").FixValue(ctx, [float(StationMode.TRACK)])
    ref.GetInputPort("tip_pose").FixValue(ctx, RigidTransform(p0))
    x = np.array(ref._track(ctx, x0))  # the 500 Hz path writes a list: REFERENCE's order
    v = REFERENCE.get(x, "v_I")
    np.testing.assert_allclose(v, [0.0, 0.0, 0.1 * T])  # a_max from rest
    np.testing.assert_allclose(REFERENCE.get(x, "p_I"), p0 + v * T)
    np.testing.assert_allclose(REFERENCE.get(x, "a_I"), v / T)
    assert REFERENCE.get(x, "roll") == pytest.approx(0.3 + 0.5 * T)
    assert REFERENCE.get(x, "mode") == StationMode.TRACK
    command = RobotCommand(1.0, p0, np.array([0.0, 0.0, 0.01]), np.array([0.1, 0.0, 0.0]),
                           0.2, 300.0, int(StationMode.HOME))
    back = REFERENCE.unpack(command.reference())
    np.testing.assert_array_equal(back["p_I"], command.p_ref)
    np.testing.assert_array_equal(back["v_I"], command.v_ref)
    np.testing.assert_array_equal(back["a_I"], command.a_ref)
    assert back["roll"] == 0.2 and back["mode"] == StationMode.HOME
