"""The hardware station: messages, port parity with the simulation, the loop over memq://
against the simulated driver, the link's safety reactions, the capture path, record/replay."""

import dataclasses
import json
import sys

import cv2
import numpy as np
import pytest
from drake import lcmt_drake_signal
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from endo_drake.cli import main
from endo_drake.diagram import MakeClosedLoop
from endo_drake.report import compute_report
from endo_drake.scenario import load_scenario
from endo_drake.signals import REFERENCE
from endo_drake.simulate import RCM_BOUND_M, replay_session
from endo_drake.stations.fixture import Workspace
from endo_drake.stations.hardware import (
    HARDWARE_ONLY_PORTS,
    SIM_ONLY_PORTS,
    LinkState,
    MakeHardwareStation,
    link_report,
)
from endo_drake.stations.link import (
    COMMAND_FIELDS,
    STATUS_FIELDS,
    LcmLogReader,
    LcmLogWriter,
    MessageError,
    RobotCommand,
    RobotStatus,
    decode_command,
    decode_images,
    decode_status,
    encode_command,
    encode_images,
    encode_status,
    utime,
)
from endo_drake.stations.session import read_session
from endo_drake.stations.sim import MakeSimStation, fix_inputs
from endo_drake.stations.sim_driver import MakeSimDriver
from endo_drake.supervision import StationMode, Target, TrackTool
from endo_drake.systems.supervisor import TimedInstruction
from endo_drake.vision.preprocess import StereoCalibration, split_interleaved

NO_CAMERAS = {"station.render_cameras": False}
#: the held right tool starts in zone C: the loop re-centres it at once (test_closed_loop)
TOOL_IN_C = {"surgeon.enabled": False, "station.initial_q": [-0.45, 0.0, 0.08, 0.0]}
TRACK_RIGHT = [TimedInstruction(0.0, TrackTool(Target.RIGHT))]


def _ports(system):
    ports = {}
    for i in range(system.num_input_ports()):
        p = system.get_input_port(i)
        ports[("in", p.get_name())] = p.size() if p.get_data_type().name == "kVectorValued" \
            else "abstract"
    for i in range(system.num_output_ports()):
        p = system.get_output_port(i)
        ports[("out", p.get_name())] = p.size() if p.get_data_type().name == "kVectorValued" \
            else "abstract"
    return ports


def _status(t=0.1, p=(0.0, 0.0, 0.08), **kw):
    values = dict(time=t, p_IT=np.array(p, float), R_IT=np.eye(3), v_IT=np.zeros(3),
                  w_IT=np.zeros(3), wrench_I=np.zeros(6), q=np.zeros(6), v=np.zeros(6))
    values.update(kw)
    return RobotStatus(**values)


# -- messages ---------------------------------------------------------------------------------

def test_status_and_command_round_trip_and_checks():
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    status = _status(1.25, 0.07 * R[:, 2], R_IT=R, v_IT=np.array([0.01, 0.0, 0.0]),
                     q=np.arange(6) * 0.1, buttons=1)  # the tip on the shaft line
    back = decode_status(encode_status(status).encode(), 0.3)
    assert back.time == pytest.approx(1.25) and back.clutch
    np.testing.assert_allclose(back.R_IT, R, atol=1e-12)
    np.testing.assert_allclose(back.q, status.q)
    msg = encode_status(status)
    assert tuple(msg.coord) == STATUS_FIELDS and msg.dim == 32

    short = encode_status(status)
    short.dim, short.val, short.coord = 31, short.val[:31], short.coord[:31]
    with pytest.raises(MessageError, match="31 values") as e:
        decode_status(short, 0.3)
    assert e.value.reason == "layout"
    renamed = encode_status(status)
    renamed.coord = ["q9", *renamed.coord[1:]]
    with pytest.raises(MessageError, match="value 0 is 'q9', expected 'tip_x'"):
        decode_status(renamed, 0.3)
    nan = encode_status(status)
    nan.val = [np.nan, *nan.val[1:]]
    with pytest.raises(MessageError, match="tip_x not finite"):
        decode_status(nan, 0.3)
    with pytest.raises(MessageError, match=r"farther than 0\.3 m") as e:
        decode_status(encode_status(_status(p=(0.0, 0.0, 0.5))), 0.3)
    assert e.value.reason == "out_of_range"
    with pytest.raises(MessageError, match="quaternion norm"):
        bad = encode_status(status)
        bad.val = [*bad.val[:3], 2.0, *bad.val[4:]]
        decode_status(bad, 0.3)
    with pytest.raises(MessageError) as e:
        decode_status(b"\x00\x01garbage", 0.3)
    assert e.value.reason == "undecodable"

    command = RobotCommand(2.0, np.array([0.0, 0.01, 0.08]), np.array([0.0, 0.0, 0.01]),
                           np.zeros(3), 0.2, 300.0, int(StationMode.TRACK), hold=True)
    msg = encode_command(command)
    assert tuple(msg.coord) == COMMAND_FIELDS
    back = decode_command(msg.encode(), 0.3, 0.02, 2000.0)
    assert back.hold and back.mode == 0 and back.stiffness == 300.0
    np.testing.assert_allclose(REFERENCE.get(back.reference(), "p_I"), command.p_ref)
    too_fast = encode_command(RobotCommand(2.0, command.p_ref, np.array([0.1, 0, 0]),
                                           np.zeros(3), 0.0, 300.0, 0))
    with pytest.raises(MessageError, match="speed"):
        decode_command(too_fast, 0.3, 0.02, 2000.0)
    with pytest.raises(MessageError, match="stiffness"):
        decode_command(encode_command(RobotCommand(2.0, command.p_ref, np.zeros(3),
                                                   np.zeros(3), 0.0, 1e6, 0)), 0.3, 0.02,
                       2000.0)


def test_images_round_trip_raw_and_jpeg():
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (27, 48, 4), dtype=np.uint8)
    right = rng.integers(0, 255, (27, 48, 4), dtype=np.uint8)
    t, l_bgr, r_bgr = decode_images(encode_images(left, right, 0.5).encode())
    assert t == 0.5
    np.testing.assert_array_equal(l_bgr, left[..., 2::-1])
    np.testing.assert_array_equal(r_bgr, right[..., 2::-1])
    smooth = np.dstack([np.tile(np.linspace(0, 255, 48, dtype=np.uint8), (27, 1))] * 4)
    _, l_jpg, _ = decode_images(encode_images(smooth, smooth, 0.5, jpeg_quality=95))
    assert np.abs(l_jpg.astype(int) - smooth[..., :3].astype(int)).mean() < 3.0
    one = encode_images(left, right, 0.5)
    one.images, one.num_images = one.images[:1], 1
    with pytest.raises(MessageError, match="1 images, expected 2"):
        decode_images(one)


def test_lcm_log_round_trip_and_truncation(tmp_path):
    writer = LcmLogWriter(tmp_path / "a.lcmlog")
    writer.write("A", b"hello", 0.5)
    writer.write("BB", b"", 1.25)
    writer.close()
    assert list(LcmLogReader(tmp_path / "a.lcmlog")) == [(0.5, "A", b"hello"),
                                                          (1.25, "BB", b"")]
    data = (tmp_path / "a.lcmlog").read_bytes()
    from endo_drake.stations.link import _HEADER
    second = len(data) - (_HEADER.size + len(b"BB"))  # where the last event starts
    for end in (len(data) - 1, second + 5):  # inside its channel name, inside its header
        (tmp_path / "cut.lcmlog").write_bytes(data[:end])
        reader = LcmLogReader(tmp_path / "cut.lcmlog")
        assert list(reader) == [(0.5, "A", b"hello")]  # a killed writer's complete events
        assert reader.truncated_at == second
    (tmp_path / "cut.lcmlog").write_bytes(data[:10])
    reader = LcmLogReader(tmp_path / "cut.lcmlog")
    assert list(reader) == [] and reader.truncated_at == 0
    (tmp_path / "bad.lcmlog").write_bytes(b"x" * 40)
    with pytest.raises(ValueError, match="no LCM sync word at byte 0"):
        list(LcmLogReader(tmp_path / "bad.lcmlog"))


def test_workspace_clamps_length_and_tilt():
    ws = Workspace(0.02, 0.2, np.deg2rad(60.0))
    assert ws.contains([0.0, 0.0, 0.08])
    np.testing.assert_allclose(ws.clamp([0.0, 0.0, 0.5]), [0.0, 0.0, 0.2])
    np.testing.assert_allclose(ws.clamp([0.0, 0.0, 0.001]), [0.0, 0.0, 0.02])
    p = ws.clamp([0.1, 0.0, 0.0])  # 90 deg tilt -> 60 deg, same length
    assert np.linalg.norm(p) == pytest.approx(0.1)
    assert np.degrees(np.arccos(p[2] / 0.1)) == pytest.approx(60.0)
    with pytest.raises(ValueError, match="min_insertion"):
        Workspace(0.2, 0.1, 0.5)


# -- ports ------------------------------------------------------------------------------------

def test_port_parity_with_the_sim_station():
    scenario = load_scenario("default")
    sim = _ports(MakeSimStation(scenario))
    hardware = _ports(MakeHardwareStation(scenario, DrakeLcm("memq://")))
    sim_names = {name for _, name in sim}
    hw_names = {name for _, name in hardware}
    assert SIM_ONLY_PORTS <= sim_names and not SIM_ONLY_PORTS & hw_names
    assert HARDWARE_ONLY_PORTS <= hw_names and not HARDWARE_ONLY_PORTS & sim_names
    shared_sim = {k: v for k, v in sim.items() if k[1] not in SIM_ONLY_PORTS}
    shared_hw = {k: v for k, v in hardware.items() if k[1] not in HARDWARE_ONLY_PORTS}
    assert shared_sim == shared_hw


# -- the station over LCM ---------------------------------------------------------------------

def _station_and_driver(scenario, velocity):
    lcm = DrakeLcm("memq://")
    builder = DiagramBuilder()
    hw = builder.AddNamedSystem("hw", MakeHardwareStation(scenario, lcm))
    driver = builder.AddNamedSystem("driver", MakeSimDriver(scenario, lcm))
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    hctx, dctx = hw.GetMyContextFromRoot(ctx), driver.GetMyContextFromRoot(ctx)
    hw.GetInputPort("tip_velocity_command").FixValue(hctx, np.asarray(velocity, float))
    hw.GetInputPort("roll_rate_command").FixValue(hctx, [0.0])
    hw.GetInputPort("mode_command").FixValue(hctx, [0.0])
    driver.GetInputPort("applied_wrench").FixValue(dctx, np.zeros(6))
    driver.GetInputPort("buttons").FixValue(dctx, [0.0])
    return sim, hw, hctx, driver, dctx


def test_station_over_lcm_moves_the_tip_like_the_simulation():
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    velocity = (0.01, 0.0, 0.005)
    station = MakeSimStation(scenario)
    sim = Simulator(station)
    fix_inputs(station, sim.get_mutable_context(), tip_velocity=velocity)
    lcm_sim, hw, hctx, driver, dctx = _station_and_driver(scenario, velocity)
    times = np.arange(0.1, 1.0001, 0.1)
    pure, linked, reported = [], [], []
    for t in times:
        sim.AdvanceTo(t)
        lcm_sim.AdvanceTo(t)
        pure.append(station.GetOutputPort("tip_pose").Eval(sim.get_context())
                    .translation().copy())
        linked.append(driver.GetOutputPort("tip_pose").Eval(dctx).translation().copy())
        reported.append(hw.GetOutputPort("tip_pose").Eval(hctx).translation().copy())
    pure, linked, reported = map(np.array, (pure, linked, reported))
    assert np.linalg.norm(pure[-1] - pure[0]) > 0.008  # it moved ~1 cm
    # The link adds a few ms of latency: within 0.2 mm of the simulation at 1.1 cm/s.
    assert np.abs(pure - linked).max() < 2e-4
    # ... and the station reports the driver's tip (2 ms old at most).
    assert np.abs(reported - linked).max() < 1e-4
    link = hw.GetOutputPort("link_status").Eval(hctx)
    assert link.state is LinkState.OK and link.rejected == {}


class _FakeDriver:
    """Publishes hand-made status messages on the station's link and reads its commands."""

    def __init__(self, scenario):
        self.scenario = scenario
        self.lcm = DrakeLcm("memq://")
        self.station = MakeHardwareStation(scenario, self.lcm)
        self.sim = Simulator(self.station)
        self.ctx = self.sim.get_mutable_context()
        self.commands = []
        self.lcm.Subscribe(scenario.hardware.command_channel,
                           lambda data: self.commands.append(lcmt_drake_signal.decode(data)))
        fix_inputs_hw(self.station, self.ctx, (0.0, 0.0, 0.01))

    def publish(self, msg):
        self.lcm.Publish(self.scenario.hardware.status_channel, msg.encode(), None)

    def run(self, until, status_every=None, p=(0.0, 0.0, 0.08)):
        """Advance to `until`, publishing a fresh status every `status_every` s."""
        t = self.ctx.get_time()
        step = status_every or (until - t)
        while t < until - 1e-9:
            if status_every:
                self.publish(encode_status(_status(t, p)))
            t = min(until, t + step)
            self.sim.AdvanceTo(t)

    def link(self):
        return self.station.GetOutputPort("link_status").Eval(self.ctx)

    def last_command(self):
        return decode_command(self.commands[-1], 1.0, 1.0, 1e9)


def fix_inputs_hw(station, ctx, velocity):
    station.GetInputPort("tip_velocity_command").FixValue(ctx, np.asarray(velocity, float))
    station.GetInputPort("roll_rate_command").FixValue(ctx, [0.0])
    station.GetInputPort("mode_command").FixValue(ctx, [0.0])


def test_stale_and_lost_status_hold_then_comanipulation():
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    fake = _FakeDriver(scenario)
    fake.run(0.02)
    assert fake.link().state is LinkState.NEVER
    assert fake.last_command().mode == StationMode.COMANIPULATION  # nothing moves before a status
    fake.run(0.3, status_every=0.002)
    assert fake.link().state is LinkState.OK
    moving = fake.last_command()
    assert moving.mode == StationMode.TRACK and not moving.hold
    assert np.linalg.norm(moving.v_ref) > 0.005  # the commanded 1 cm/s
    # The driver stops publishing: hold after 50 ms ...
    fake.run(0.36)
    link = fake.link()
    assert link.state is LinkState.STALE and "holding" in link.reason
    held = [c for c in (decode_command(m, 1, 1, 1e9) for m in fake.commands)
            if c.time > 0.351]
    assert len(held) >= 3
    assert all(c.hold and c.mode == StationMode.TRACK and np.allclose(c.v_ref, 0.0) for c in held)
    assert all(np.allclose(c.p_ref, held[0].p_ref) for c in held)  # frozen, no motion
    # ... comanipulation after 500 ms, saying why.
    fake.run(0.9)
    link = fake.link()
    assert link.state is LinkState.LOST and "comanipulation" in link.reason
    assert fake.last_command().mode == StationMode.COMANIPULATION
    # A fresh status: tracking resumes.
    fake.run(1.0, status_every=0.002)
    assert fake.link().state is LinkState.OK
    assert fake.last_command().mode == StationMode.TRACK


def test_the_link_logs_each_change_of_state_once(caplog):
    """The receiver logs each change of the link's state from its update, the state before
    kept in its Context (the link_status port's Calc is pure): once a change, and the state
    it keeps is the port's at every age of the status."""
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    fake = _FakeDriver(scenario)
    with caplog.at_level("INFO", logger="endo_drake.stations.hardware"):
        fake.run(0.02)
        fake.run(0.3, status_every=0.002)
        for _ in range(3):
            fake.link()  # (evaluating the port logs nothing)
        fake.run(0.36)
        fake.run(0.9)
        fake.run(1.0, status_every=0.002)
    changes = [r.getMessage().split(": ", 1)[1] for r in caplog.records
               if r.getMessage().startswith("robot link at")]
    assert [c.split()[-1] for c in changes] == ["(comanipulation)", "ok", "holding",
                                                "comanipulation", "(comanipulation)", "ok"]
    receiver = fake.station.GetSubsystemByName("status_receiver")
    received = receiver.GetMyContextFromRoot(fake.ctx).get_abstract_state(0).get_value()
    states = set()
    for now in np.arange(0.9, 1.8, 0.0005):
        state = receiver._link(received, now).state
        assert receiver._link_state(received, now) is state
        states.add(state)
    assert states == {LinkState.SYNC, LinkState.OK, LinkState.STALE, LinkState.LOST}
    never = dataclasses.replace(received, status=None)
    assert receiver._link_state(never, 1.0) is receiver._link(never, 1.0).state \
        is LinkState.NEVER


def test_malformed_and_out_of_order_status_are_rejected_and_counted():
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    fake = _FakeDriver(scenario)
    fake.run(0.1, status_every=0.002, p=(0.0, 0.0, 0.08))
    good = fake.station.GetOutputPort("tip_pose").Eval(fake.ctx).translation().copy()
    t = fake.ctx.get_time()
    short = encode_status(_status(t + 0.001))
    short.dim, short.val, short.coord = 3, short.val[:3], short.coord[:3]
    nan = encode_status(_status(t + 0.001))
    nan.val = [*nan.val[:2], float("nan"), *nan.val[3:]]
    far = encode_status(_status(t + 0.001, p=(0.0, 0.0, 2.0)))
    backwards = encode_status(_status(t - 0.05, p=(0.0, 0.01, 0.08)))
    for msg in (short, nan, far, backwards):
        fake.publish(msg)
    fake.lcm.Publish(scenario.hardware.status_channel, b"not lcm", None)
    fake.sim.AdvanceTo(t + 0.004)
    link = fake.link()
    assert link.rejected == {"layout": 1, "not_finite": 1, "out_of_range": 1,
                             "out_of_order": 1, "undecodable": 1}
    np.testing.assert_allclose(fake.station.GetOutputPort("tip_pose").Eval(fake.ctx)
                               .translation(), good)  # none of them got through


def _run_with_clock(fake, until, clock, every=0.002):
    """fake.run, the statuses stamped by `clock(station time)` (a driver's own clock)."""
    t = fake.ctx.get_time()
    while t < until - 1e-9:
        fake.publish(encode_status(_status(clock(t))))
        t = min(until, t + every)
        fake.sim.AdvanceTo(t)


@pytest.mark.parametrize("fault", ["one status from the future", "driver restart"])
def test_a_clock_that_goes_back_is_followed_not_locked_out(fault, caplog):
    """Issue 29, item 2: one status stamped far in the future, or a driver whose clock starts
    again, made every later genuine status "out_of_order" for good (comanipulation until a
    restart, 500 warnings a second). The link follows the new clock after RESYNC_AFTER
    consistent statuses, and logs a reason at most once a second."""
    from endo_drake.stations.link import RESYNC_AFTER
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    fake = _FakeDriver(scenario)
    fake.run(0.2, status_every=0.002)
    assert fake.link().state is LinkState.OK
    if fault == "one status from the future":
        fake.publish(encode_status(_status(fake.ctx.get_time() + 1000.0)))
        clock = lambda t: t  # noqa: E731  (the genuine statuses go on)
    else:
        clock = lambda t: t - 0.2  # noqa: E731  (the driver restarted at 0.2 s)
    with caplog.at_level("WARNING", logger="endo_drake.stations.hardware"):
        _run_with_clock(fake, 1.2, clock)
    link = fake.link()
    assert link.state is LinkState.OK, link.reason
    assert 1 <= link.rejected["out_of_order"] <= RESYNC_AFTER
    order = [r for r in caplog.records if "out_of_order" in r.getMessage()]
    assert len(order) <= 2  # not one a message
    assert any("clock went back" in r.getMessage() for r in caplog.records)
    assert fake.last_command().mode == StationMode.TRACK


def test_out_of_order_messages_that_are_not_one_clock_are_never_accepted():
    """Resynchronizing needs RESYNC_AFTER messages in a row whose times increase: a stale
    stream replayed out of order, or a single old message now and then, stays refused."""
    from endo_drake.stations.link import RESYNC_AFTER, screen_messages
    raws = [encode_status(_status(t)).encode() for t in (0.5, *(0.1, 0.3, 0.2, 0.4) * 5)]
    decode = lambda raw: decode_status(raw, 0.3)  # noqa: E731
    good, errors, pending = screen_messages(raws, decode, -np.inf, b"", "status")
    assert [m.time for _, m in good] == [0.5]
    assert len(errors) == len(raws) - 1 and len(pending) < RESYNC_AFTER
    run = [encode_status(_status(0.01 * k)).encode() for k in range(1, RESYNC_AFTER + 1)]
    good, errors, pending = screen_messages(run[:4], decode, 0.5, raws[0], "status")
    assert good == [] and len(pending) == 4
    good, errors, pending = screen_messages(run[4:], decode, 0.5, raws[0], "status", pending)
    assert [m.time for _, m in good] == pytest.approx([0.01 * k for k in
                                                       range(1, RESYNC_AFTER + 1)])
    assert pending == () and len(errors) == RESYNC_AFTER - 4


@pytest.mark.parametrize("change, message", [
    (dict(w_IT=np.array([0.0, 50.0, 0.0])), "tip angular speed 50 rad/s above 10"),
    (dict(wrench_I=np.array([0, 0, 0, 0, 0, 1e9])), "hand force 1e\\+09 N above 200"),
    (dict(wrench_I=np.array([30.0, 0, 0, 0, 0, 0])), "hand torque 30 N m above 20"),
    (dict(v=np.array([0, 0, 40.0, 0, 0, 0])), "joint speeds"),
    (dict(p_IT=np.array([0.0, 0.0, -0.05])), "behind the incision"),
    (dict(R_IT=cv2.Rodrigues(np.array([0.5, 0.0, 0.0]))[0]), "misses the incision by 38"),
])
def test_physically_impossible_status_is_refused(change, message):
    """Issue 29, item 7: 50 rad/s, a 1e9 N wrench, the tip behind the incision, an
    orientation off the shaft line were accepted."""
    with pytest.raises(MessageError, match=message) as e:
        decode_status(encode_status(_status(**change)), 0.3)
    assert e.value.reason == "out_of_range"


def test_a_tip_that_jumps_is_refused_and_the_link_goes_on():
    """Issue 29, item 7: a 10 cm jump in 2 ms was accepted. It is refused (the arm cannot
    move so), and the genuine statuses after it still are the arm's."""
    from endo_drake.stations.link import status_follows
    with pytest.raises(MessageError, match=r"jumped 100\.0 mm in 2\.0 ms"):
        status_follows(_status(0.100), _status(0.102, p=(0.0, 0.0, 0.18)))
    status_follows(_status(0.1), _status(0.2, p=(0.0, 0.0, 0.09)))  # 1 cm in 100 ms: fine
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    fake = _FakeDriver(scenario)
    fake.run(0.1, status_every=0.002)
    good = fake.station.GetOutputPort("tip_pose").Eval(fake.ctx).translation().copy()
    t = fake.ctx.get_time()
    fake.publish(encode_status(_status(t + 0.001, p=(0.0, 0.0, 0.18))))
    fake.sim.AdvanceTo(t + 0.004)
    assert fake.link().rejected == {"out_of_range": 1}
    np.testing.assert_allclose(fake.station.GetOutputPort("tip_pose").Eval(fake.ctx)
                               .translation(), good)
    fake.run(0.2, status_every=0.002)
    assert fake.link().state is LinkState.OK and fake.link().rejected == {"out_of_range": 1}


def test_commands_are_clamped_to_the_speed_limit_and_the_workspace():
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    fake = _FakeDriver(scenario)
    fix_inputs_hw(fake.station, fake.ctx, (0.0, 0.0, 1.0))  # 1 m/s inwards, 50x the limit
    fake.run(2.0, status_every=0.002, p=(0.0, 0.0, 0.19))  # the tip near max insertion
    commands = [decode_command(c, 1, 1, 1e9) for c in fake.commands]
    v_max = scenario.servo.tip_speed_limit_m_per_s
    assert max(np.linalg.norm(c.v_ref) for c in commands) <= v_max * (1 + 1e-6)
    assert max(np.linalg.norm(c.p_ref) for c in commands) <= \
        scenario.hardware.max_insertion_m + 1e-9
    assert commands[-1].p_ref[2] == pytest.approx(scenario.hardware.max_insertion_m)


def test_driver_watchdog_and_rejected_commands():
    scenario = load_scenario("default", overrides=NO_CAMERAS)
    lcm = DrakeLcm("memq://")
    driver = MakeSimDriver(scenario, lcm)
    sim = Simulator(driver)
    ctx = sim.get_mutable_context()
    driver.GetInputPort("applied_wrench").FixValue(ctx, np.zeros(6))
    driver.GetInputPort("buttons").FixValue(ctx, [0.0])
    receiver = driver.GetSubsystemByName("command_receiver")
    rctx = receiver.GetMyContextFromRoot(ctx)
    channel = scenario.hardware.command_channel
    p = np.array([0.0, 0.0, 0.08])
    for k in range(50):  # 0.1 s of good commands at 2 ms
        t = 0.002 * k
        lcm.Publish(channel, encode_command(RobotCommand(t, p, np.zeros(3), np.zeros(3), 0.0,
                                                         300.0, 0)).encode(), None)
        sim.AdvanceTo(t + 0.002)
    assert REFERENCE.get(receiver.GetOutputPort("reference").Eval(rctx),
                         "mode") == StationMode.TRACK
    bad = encode_command(RobotCommand(0.2, p, np.zeros(3), np.zeros(3), 0.0, 300.0, 0))
    bad.val = [*bad.val[:11], 7.0, 0.0]  # mode 7
    lcm.Publish(channel, bad.encode(), None)
    lcm.Publish(channel, encode_command(RobotCommand(0.01, p, np.zeros(3), np.zeros(3), 0.0,
                                                     300.0, 0)).encode(), None)  # old
    sim.AdvanceTo(0.104)
    assert receiver.counts(rctx)["rejected"] == {"out_of_range": 1, "out_of_order": 1}
    sim.AdvanceTo(0.25)  # no command for > 100 ms: the watchdog
    assert REFERENCE.get(receiver.GetOutputPort("reference").Eval(rctx),
                         "mode") == StationMode.COMANIPULATION


# -- the closed loop over LCM, recording and replay -------------------------------------------

def _loop(scenario, duration, **kw):
    loop = MakeClosedLoop(scenario, instructions=TRACK_RIGHT, **kw)
    sim = Simulator(loop.diagram)
    sim.AdvanceTo(duration)
    return loop, sim.get_context()


def test_closed_loop_over_lcm_follows_the_simulated_path():
    """The unchanged controller (oracle-3d: the simulated driver's truth) re-centres the tool
    over LCM along the path it takes in the simulation."""
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    paths = {}
    for hardware in (False, True):
        loop, ctx = _loop(scenario, 4.0, oracle="oracle-3d", hardware=hardware)
        paths[hardware] = np.array([s.tip_I for s in loop.run_log(ctx).samples])
    sim, lcm = paths[False], paths[True]
    assert len(sim) == len(lcm)
    assert np.linalg.norm(sim[-1] - sim[0]) > 0.01  # the scope moved > 1 cm
    # The link adds ~6 ms of latency (status 2 ms, command 4 ms) at <= 2 cm/s.
    assert np.linalg.norm(sim - lcm, axis=1).max() < 5e-4
    link = loop.station.GetOutputPort("link_status").Eval(
        loop.station.GetMyContextFromRoot(ctx))
    assert link.ok and link.rejected == {}


def test_a_context_cloned_mid_run_counts_the_link_as_the_original():
    """The link's counts (messages, latencies, clamps) are the Context's state: a context of
    the hardware loop cloned at 1 s and advanced to 2 s gives the original's counts at 2 s,
    and the clone's own stay those of 1 s while the original runs on. (The messages on the
    wire are the LCM's, not the Context's: the test gives the clone those in flight at 1 s.)"""
    from pydrake.systems.analysis import InitializeParams
    scenario = load_scenario("default", overrides={**TOOL_IN_C, **NO_CAMERAS})
    lcm = DrakeLcm("memq://")
    loop = MakeClosedLoop(scenario, instructions=TRACK_RIGHT, oracle="oracle-3d",
                          hardware=True, lcm=lcm)
    queues = [loop.station.GetSubsystemByName("status_receiver").queue,
              loop.driver.GetSubsystemByName("command_receiver").queue]
    sim = Simulator(loop.diagram)
    sim.AdvanceTo(1.001)  # between two steps: what was sent is in the receivers' queues
    in_flight = [list(queue.items) for queue in queues]
    clone = sim.get_context().Clone()
    at_clone = link_report(loop, clone)
    sim.AdvanceTo(2.0)
    original = link_report(loop, sim.get_context())
    assert link_report(loop, clone) == at_clone  # nothing shared with the original
    assert original["status_accepted"] > at_clone["status_accepted"] > 400
    lcm.HandleSubscriptions(0)  # the original's last messages off the wire ...
    for queue, items in zip(queues, in_flight, strict=True):
        queue.items.clear()  # ... and the clone's in flight instead
        queue.items.extend(items)
    again = Simulator(loop.diagram, clone)
    again.Initialize(InitializeParams(suppress_initialization_events=True))
    again.AdvanceTo(2.0)
    assert link_report(loop, clone) == original
    tip = [loop.station.GetOutputPort("tip_pose").Eval(loop.station.GetMyContextFromRoot(c))
           .translation() for c in (sim.get_context(), clone)]
    np.testing.assert_array_equal(tip[0], tip[1])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """5 s of the full-vision re-centring loop, simulated and over LCM (recorded)."""
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    folder = tmp_path_factory.mktemp("session")
    runs = {hardware: _loop(scenario, 5.0, hardware=hardware,
                            record=folder if hardware else None)
            for hardware in (False, True)}
    runs[True][0].session.close()
    return scenario, runs, folder


def test_full_vision_loop_over_lcm_behaves_like_the_simulation(recorded):
    """With vision the paths part (a few ms of lag can make the localizer pick the other jaw
    in a frame), so compare behaviour: the same re-centring, in about the same time."""
    scenario, runs, _ = recorded
    config = scenario.supervisor_config()
    reports = {hw: compute_report(loop.run_log(ctx), config, 0.02, RCM_BOUND_M)
               for hw, (loop, ctx) in runs.items()}
    sim, lcm = reports[False], reports[True]
    assert len(sim["correction_times_s"]["image"]) == len(lcm["correction_times_s"]["image"]) == 1
    assert abs(sim["correction_times_s"]["image"][0]
               - lcm["correction_times_s"]["image"][0]) < 0.5
    for loop, ctx in runs.values():
        assert loop.run_log(ctx).samples[-1].mode == "holding"
    assert abs(sim["zone_presence"]["image"]["A"] - lcm["zone_presence"]["image"]["A"]) < 0.1
    assert lcm["max_tip_speed_m_s"] <= 0.02 * 1.05 and lcm["safety_violations"] == 0
    loop, ctx = runs[True]
    link = loop.station.GetOutputPort("link_status").Eval(
        loop.station.GetMyContextFromRoot(ctx))
    assert link.ok and link.rejected == {}


def test_recorded_session_replays_through_the_controller(recorded, tmp_path):
    scenario, _, folder = recorded
    info = read_session(folder)
    assert info["frames"] >= 30 and info["events"] > 3000
    report = replay_session(scenario, folder, out_dir=tmp_path, progress=False)
    assert report["commands_compared"] > 1500
    # The same controller on the recorded status and video sends the recorded commands.
    assert report["velocity_difference_rms_m_s"] < 0.01 * report["recorded_speed_rms_m_s"]
    assert json.loads((tmp_path / "replay_report.json").read_text())["commands_compared"]


def test_a_session_that_was_never_closed_replays_up_to_its_last_message(tmp_path):
    """Issue 29, item 1: a recording killed (SIGKILL) after 8 s had no session.json, an empty
    video and times file, and a log whose last event was cut short, on which the reader
    raised: --replay refused it. Here the recorder is never closed (as in a kill) and the
    log's last event is cut: everything up to there replays."""
    scenario = load_scenario("default", overrides=TOOL_IN_C)
    folder = tmp_path / "session"
    loop, _ = _loop(scenario, 2.0, hardware=True, record=folder)
    info = json.loads((folder / "session.json").read_text())
    assert info["complete"] is False and len(info["image_size"]) == 2
    frames = sorted((folder / "camera").glob("*.png"))
    times = (folder / "camera.times.csv").read_text().splitlines()
    assert len(frames) >= 15 and len(times) - 1 == len(frames)  # every frame with its time
    log = folder / "session.lcmlog"
    log.write_bytes(log.read_bytes()[:-7])  # the kill cut the last event short
    (folder / "camera.times.csv").write_text("\n".join(times) + "\n" + "99,")  # and a row
    report = replay_session(scenario, folder, out_dir=tmp_path / "rerun", progress=False)
    assert report["commands_compared"] > 500
    assert report["velocity_difference_rms_m_s"] < 0.01 * report["recorded_speed_rms_m_s"]
    assert "not closed" in read_session(folder)["note"]
    loop.session.close()
    assert json.loads((folder / "session.json").read_text())["complete"] is True


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigterm_stops_a_hardware_run_as_ctrl_c_does(tmp_path):
    """Issue 29, item 1: SIGTERM (what `timeout` and service managers send) was not handled:
    the run died without its report or a closed recording."""
    import os
    import signal
    import subprocess
    import time
    record, out = tmp_path / "session", tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "endo_drake.cli", "hardware", "--sim-driver", "--oracle",
         "oracle-3d", "--duration", "120", "--quiet", "--no-replay", "--record", str(record),
         "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        log = record / "session.lcmlog"
        while time.monotonic() < deadline and not (log.is_file() and log.stat().st_size
                                                   > 100_000):
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, output
    assert json.loads((record / "session.json").read_text())["complete"] is True
    assert json.loads((out / "report.json").read_text())["sim_time_s"] < 120


def test_replay_of_a_folder_that_is_not_a_session(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a recorded session"):
        replay_session(load_scenario("default"), tmp_path)


# -- the capture path -------------------------------------------------------------------------

def test_interleaved_video_through_the_capture_path(tmp_path):
    """Rendered stereo pairs -> row-interleaved frames in a video file -> the hardware
    station's framegrabber path (split, rows upsampled, rectified) -> the pairs again."""
    scenario = load_scenario("default", overrides={"surgeon.enabled": False})
    station = MakeSimStation(scenario)
    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    fix_inputs(station, ctx, tip_velocity=(0.0, 0.01, 0.0))
    pairs = []
    for k in range(3):
        sim.AdvanceTo(0.1 * k + 0.002)
        pairs.append([np.asarray(station.GetOutputPort(f"{side}_image").Eval(ctx).data)
                      [..., 2::-1].copy() for side in ("left", "right")])
    h, w = pairs[0][0].shape[:2]
    video = tmp_path / "grab.mkv"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 60.0, (w, h))
    for left, right in pairs:
        frame = np.empty_like(left)
        frame[0::2], frame[1::2] = left[0::2], right[1::2]  # the framegrabber's rows
        writer.write(frame)
    writer.release()
    # A calibration of the simulated camera (no distortion, the right camera 1.6 mm along x).
    f = w / 2 / np.tan(np.deg2rad(scenario.endoscope.field_of_view_deg) / 2)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    calibration = StereoCalibration((w, h), K, np.zeros(5), K, np.zeros(5), np.eye(3),
                                    np.array([-0.0016, 0.0, 0.0]))
    path = calibration.save(tmp_path / "calibration.json")
    hw_scenario = load_scenario("default", overrides={
        "hardware.camera": str(video), "hardware.camera_layout": "interleaved",
        "hardware.calibration_file": str(path), "camera.frame_rate_hz": 10.0})
    hardware = MakeHardwareStation(hw_scenario, DrakeLcm("memq://"))
    hsim = Simulator(hardware)
    hctx = hsim.get_mutable_context()
    fix_inputs_hw(hardware, hctx, (0.0, 0.0, 0.0))
    for k, (left, right) in enumerate(pairs):
        hsim.AdvanceTo(0.1 * k + 0.001)
        got = [np.asarray(hardware.GetOutputPort(f"{side}_image").Eval(hctx).data)[..., 2::-1]
               for side in ("left", "right")]
        expected = calibration.rectify(*split_interleaved(
            np.where(np.arange(h)[:, None, None] % 2 == 0, left, right).astype(np.uint8)))
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])
        # ... and the views come back close to the rendered ones (the rows were halved).
        for view, original in zip(got, (left, right), strict=True):
            assert np.abs(view.astype(int) - original.astype(int)).mean() < 4.0
        assert hardware.GetOutputPort("image_time").Eval(hctx)[0] == pytest.approx(0.1 * k)


# -- the command line ---------------------------------------------------------------------------

def test_cli_hardware_sim_driver_and_refusals(tmp_path, capsys):
    out = tmp_path / "hw"
    assert main(["hardware", "--sim-driver", "--duration", "1", "--quiet", "--no-replay",
                 "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["loop"]["station"] == "hardware+sim-driver"
    assert report["link"]["status_accepted"] > 400 and report["link"]["state"] == "ok"
    assert "robot link: ok" in capsys.readouterr().out
    assert main(["hardware", "--duration", "1"]) == 2
    assert "memq://" in capsys.readouterr().err
    assert main(["hardware", "--replay", str(tmp_path)]) == 2
    assert "not a recorded session" in capsys.readouterr().err
    assert main(["hardware", "--set", "hardware.lcm_url=udpm://239.255.76.67:7667"]) == 2
    assert "ttl=0" in capsys.readouterr().err


def test_utime():
    assert utime(1.5) == 1_500_000


def test_a_refused_camera_message_is_counted_and_logged_once(caplog):
    """A frame of the wrong size stays the latest message on the channel: the receiver
    refuses it once (one count, one warning), not at every update, keeps the last good frame
    and takes the next good message."""
    import logging

    from pydrake.systems.analysis import Simulator

    from endo_drake.stations.hardware import ImageReceiver
    receiver = ImageReceiver(64, 48, 0.002)
    context = receiver.CreateDefaultContext()
    port = receiver.GetInputPort("lcmt_image_array")
    good = np.full((48, 64, 3), 90, np.uint8)
    port.FixValue(context, encode_images(good, good, 0.001))
    sim = Simulator(receiver, context)
    sim.AdvanceTo(0.004)
    assert receiver.frames(context) == 1
    small = np.zeros((24, 32, 3), np.uint8)
    port.FixValue(context, encode_images(small, small, 0.005))
    with caplog.at_level(logging.WARNING, logger="endo_drake.stations.hardware"):
        sim.AdvanceTo(0.1)  # 48 updates with the bad message still the latest
    assert receiver.rejected(context) == {"layout": 1}
    assert sum("rejected camera frame" in r.getMessage() for r in caplog.records) == 1
    time_port = receiver.GetOutputPort("image_time")
    assert time_port.Eval(context)[0] == pytest.approx(0.001)  # the last good frame stays
    port.FixValue(context, encode_images(good, good, 0.2))
    sim.AdvanceTo(0.21)
    assert receiver.frames(context) == 2 and time_port.Eval(context)[0] == pytest.approx(0.2)
