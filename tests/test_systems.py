"""The controller's stages one by one: timing, frame sources and latency, segmenter and
localizer on bad frames, the oracle."""

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from endo_drake.measurement import DelayLine, StageTiming, TipMeasurements, tool_tip
from endo_drake.stations.camera import TrueTip
from endo_drake.systems.camera_source import FrameLatency, FrameSource, StereoFrame, open_frames
from endo_drake.systems.diagnostics import count_status
from endo_drake.systems.localizer import measure
from endo_drake.systems.oracle import OracleNoise, oracle_measurements
from endo_drake.systems.segmenter import ToolMask, ToolSegmenter, check_frame


def test_delay_line_releases_after_the_delay_and_forgets_old_samples():
    line = DelayLine(0.3)
    released = []
    for k in range(10):  # capture at 0.1 k, look at 0.1 k + 0.05
        line = line.pushed(0.1 * k, k)
        released.append(line.latest(0.1 * k + 0.05))
        assert len(line) <= 4  # what can never be released again is gone
    assert released == [None, None, None, 0, 1, 2, 3, 4, 5, 6]
    assert line.latest(0.9 + 0.3) == 9
    assert line.pushed(0.5, "again") is line  # not newer than the last capture
    with pytest.raises(ValueError):
        DelayLine(-1.0)


def test_stage_timing_offsets():
    timing = StageTiming(9.0, 0.34, 0.001)
    T = 1 / 9
    assert timing.estimator_offset == pytest.approx(0.342 - 3 * T)
    assert timing.servo_offset - timing.estimator_offset == pytest.approx(0.002)
    assert timing.frame_to_command_s == pytest.approx(0.344)
    assert StageTiming(60.0, 0.0).estimator_offset == pytest.approx(0.002)
    with pytest.raises(ValueError, match="too short"):
        StageTiming(500.0, 0.0, 0.001)


def test_tool_tip_means_and_measurement():
    t = tool_tip("right", [(10, 20), (14, 22)], [2.0, float("nan")])
    assert t.xy == (12.0, 21.0) and t.disparity == 2.0
    assert np.allclose(t.measurement, [12, 21, 2])
    assert tool_tip("left", [(1, 1)], [float("nan")]).measurement is None
    with pytest.raises(ValueError):
        tool_tip("left", [], [])


@pytest.fixture
def frames(tmp_path):
    images = []
    for i in range(4):
        img = np.zeros((40, 64, 3), np.uint8)
        img[:, :32] = 30 + 40 * i   # left half
        img[:, 32:] = 200           # right half
        images.append(img)
    folder = tmp_path / "folder"
    folder.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 40))
    for img in images:
        writer.write(img)
    writer.release()
    return folder, video


def test_frame_reader_folder_video_and_side_by_side(frames, tmp_path):
    folder, video = frames
    reader = open_frames(folder)
    assert reader.shape == (40, 64, 3) and reader.first[1] is None
    n = 1 + sum(1 for _ in iter(reader.read, None))
    assert n == 4
    sbs = open_frames(video, layout="side-by-side")
    left, right = sbs.first
    assert left.shape == (40, 32, 3) and right.shape == (40, 32, 3)
    assert abs(int(right.mean()) - 200) < 10 and int(left.mean()) < 60
    with pytest.raises(FileNotFoundError, match="no such"):
        open_frames(tmp_path / "missing.avi")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no images"):
        open_frames(tmp_path / "empty")
    with pytest.raises(ValueError, match="layout"):
        open_frames(folder, layout="anaglyph")


def test_frame_source_through_latency(frames):
    folder, _ = frames
    builder = DiagramBuilder()
    source = builder.AddSystem(FrameSource(open_frames(folder, "side-by-side"), 10.0))
    timing = StageTiming(10.0, 0.2, 0.001)
    latency = builder.AddSystem(FrameLatency(timing, 32, 40))
    for name in ("left_image", "right_image", "image_time"):
        builder.Connect(source.GetOutputPort(name), latency.GetInputPort(name))
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = latency.GetMyContextFromRoot(sim.get_context())
    sim.AdvanceTo(0.15)
    assert latency.GetOutputPort("frame").Eval(ctx) is None  # nothing 0.2 s old yet
    sim.AdvanceTo(0.35)
    frame = latency.GetOutputPort("frame").Eval(ctx)
    assert isinstance(frame, StereoFrame) and frame.time == pytest.approx(0.1)
    assert frame.left.shape == (40, 32, 3) and frame.right is not None
    assert int(frame.left.mean()) == 70  # the second image (30 + 40)
    sim.AdvanceTo(1.0)
    source_context = source.GetMyContextFromRoot(sim.get_context())
    assert source.finished(source_context) and source.frames_read(source_context) == 3


def _frame(h=40, w=64, value=100):
    img = np.full((h, w, 3), value, np.uint8)
    return StereoFrame(7, 1.5, img, img.copy())


def test_bad_frames_and_segmenter_failures_are_statuses():
    assert check_frame(_frame(), 40, 64) == "ok"
    assert "expected (40, 64, 3)" in check_frame(_frame(30, 64), 40, 64)
    assert "all black" in check_frame(_frame(value=0), 40, 64)

    calls = []

    def broken(bgr):
        calls.append(1)
        raise RuntimeError("CUDA out of memory")
    seg = ToolSegmenter(broken, 40, 64)
    out = seg.mask(_frame())
    assert out.mask is None and out.status.startswith("segmenter failed: RuntimeError")
    assert count_status(out.status) == ("segmenter failed", None)  # what VisionCounts counts
    # computed once a frame: the output depends on its input alone (Drake's cache)
    context = seg.CreateDefaultContext()
    seg.GetInputPort("frame").FixValue(context, _frame())
    first = seg.GetOutputPort("mask").Eval(context)
    context.SetTime(3.0)
    assert seg.GetOutputPort("mask").Eval(context) is first and len(calls) == 2
    m = measure(out)
    assert m.tools == () and m.frame == 7 and m.status.startswith("segmenter failed")
    nothing = measure(ToolMask(_frame(), np.zeros((40, 64), bool), "ok"))
    assert nothing.status == "no tips" and nothing.capture_time == 1.5
    assert measure(ToolMask(None, None, "no frame")) == TipMeasurements()


def test_oracle_noise_dropout_and_determinism():
    tips = [TrueTip("right", jaw, (0.01, 0.0, 0.08), (300.0 + i, 130.0), True)
            for i, jaw in enumerate("ab")]
    tips.append(TrueTip("left", "a", (0.0, 0.0, -0.01), (float("nan"),) * 2, False))
    exact = oracle_measurements(tips, 1.0, 3, 78.0, 0.0016, (270, 480))
    (tool,) = exact.tools
    assert tool.side == "right" and tool.xy == (300.5, 130.0)
    assert tool.disparity == pytest.approx(78.0 * 0.0016 / 0.08)
    noisy = [oracle_measurements(tips, 1.0, k, 78.0, 0.0016, (270, 480), OracleNoise(1.0, 0.1,
                                                                                     0.5))
             for k in range(200)]
    kept = sum(bool(m.tools) for m in noisy)
    assert 70 < kept < 130  # dropout 0.5
    again = oracle_measurements(tips, 1.0, 5, 78.0, 0.0016, (270, 480), OracleNoise(1.0, 0.1,
                                                                                    0.5))
    assert again == noisy[5]
    with pytest.raises(ValueError):
        OracleNoise(dropout=2.0)


def test_closed_jaws_are_one_true_tip():
    from endo_drake.systems.recorder import visible_tips
    closed = [TrueTip("right", "a", (0, 0, 0.08), (100.0, 50.0), True),
              TrueTip("right", "b", (0, 0, 0.08), (103.0, 54.0), True),
              TrueTip("left", "a", (0, 0, 0.08), (10.0, 50.0), True),
              TrueTip("left", "b", (0, 0, 0.08), (40.0, 50.0), True)]
    assert visible_tips(closed, 12.0) == [("left", (10.0, 50.0)), ("left", (40.0, 50.0)),
                                          ("right", (101.5, 52.0))]
    hidden = [TrueTip("right", "a", (0, 0, 0.08), (100.0, 50.0), False)]
    assert visible_tips(hidden, 12.0) == []


def test_estimator_restarts_a_filter_behind_the_camera():
    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform
    from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

    from endo_drake.estimation import TipEKF
    from endo_drake.systems.estimator import TipEstimator, unpack_estimates
    timing = StageTiming(10.0, 0.0, 0.001)
    builder = DiagramBuilder()
    est = builder.AddSystem(TipEstimator(timing, lambda: TipEKF(78, 78, 240, 135, 0.0016,
                                                                0.1)))
    # A right tool measured at 8 cm, and the camera flying forward at 1 m/s: the prediction
    # soon puts the tip behind the camera.
    m = TipMeasurements(0.0, 0, (tool_tip("right", [(240.0, 135.0)], [78 * 0.0016 / 0.08]),),
                        "ok", (270, 480))
    builder.Connect(builder.AddSystem(ConstantValueSource(AbstractValue.Make(m)))
                    .get_output_port(0), est.GetInputPort("tip_measurements"))
    builder.Connect(builder.AddSystem(ConstantVectorSource([0, 0, 1.0, 0, 0, 0]))
                    .get_output_port(0), est.GetInputPort("camera_twist"))
    builder.Connect(builder.AddSystem(ConstantValueSource(AbstractValue.Make(RigidTransform())))
                    .get_output_port(0), est.GetInputPort("camera_pose"))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.AdvanceTo(0.35)
    ctx = est.GetMyContextFromRoot(sim.get_context())
    (s, age) = unpack_estimates(est.GetOutputPort("tip_estimates").Eval(ctx))["right"]
    assert est.estimator_state(sim.get_context()).counts["non-physical"] >= 1
    assert age >= 1e9 and np.allclose(s, 0.0)  # no estimate rather than one behind the camera


class _ReleasedAt(LeafSystem):
    """Frame 0 (captured at 0 s, a right tip at 8 cm) from `release_s` on; nothing before."""

    def __init__(self, release_s: float) -> None:
        super().__init__()
        from pydrake.common.value import AbstractValue
        self.release_s = release_s
        self.DeclareAbstractOutputPort("tip_measurements",
                                       lambda: AbstractValue.Make(TipMeasurements()),
                                       self._calc, prerequisites_of_calc={self.time_ticket()})

    def _calc(self, context, output) -> None:
        m = TipMeasurements(0.0, 0, (tool_tip("right", [(240.0, 135.0)],
                                              [78 * 0.0016 / 0.08]),), "ok", (270, 480))
        output.set_value(m if context.get_time() >= self.release_s else TipMeasurements())


def test_tip_estimator_takes_a_frame_at_its_capture_time():
    """The frame arrives 0.3 s after its capture while the camera moves towards the tip at
    5 cm/s: a filter that keeps its steps puts the tip where it is now (1.5 cm nearer than
    when it was captured), one that does not where it was."""
    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform
    from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

    from endo_drake.estimation import TipEKF
    from endo_drake.systems.estimator import TipEstimator, unpack_estimates
    depths = {}
    for keep in (0, 5):
        timing = StageTiming(10.0, 0.3, 0.001)
        builder = DiagramBuilder()
        est = builder.AddSystem(TipEstimator(timing, lambda keep=keep: TipEKF(
            78, 78, 240, 135, 0.0016, 0.1, max_lag_steps=keep)))
        builder.Connect(builder.AddSystem(_ReleasedAt(0.25)).get_output_port(0),
                        est.GetInputPort("tip_measurements"))
        builder.Connect(builder.AddSystem(ConstantVectorSource([0, 0, 0.05, 0, 0, 0]))
                        .get_output_port(0), est.GetInputPort("camera_twist"))
        builder.Connect(builder.AddSystem(ConstantValueSource(AbstractValue.Make(
            RigidTransform()))).get_output_port(0), est.GetInputPort("camera_pose"))
        sim = Simulator(builder.Build())
        sim.AdvanceTo(0.31)  # the estimator's first step with the frame: 0.302 s
        ctx = est.GetMyContextFromRoot(sim.get_context())
        s, _ = unpack_estimates(est.GetOutputPort("tip_estimates").Eval(ctx))["right"]
        depths[keep] = s[2]
    assert np.isclose(depths[0], 0.08, atol=1e-6)
    assert np.isclose(depths[5], 0.08 - 0.05 * 0.3, atol=1e-6)


def test_tip_estimator_gives_each_sides_covariance_and_track_age():
    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform
    from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

    from endo_drake.estimation import TipEKF
    from endo_drake.systems.estimator import TipEstimator, unpack_uncertainty
    timing = StageTiming(10.0, 0.0, 0.001)
    builder = DiagramBuilder()
    est = builder.AddSystem(TipEstimator(timing, lambda: TipEKF(78, 78, 240, 135, 0.0016,
                                                                0.1)))
    m = [TipMeasurements(0.0, k, (tool_tip("right", [(240.0, 135.0)], [78 * 0.0016 / 0.08]),),
                         "ok", (270, 480)) for k in range(2)]
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(m[0])))
    builder.Connect(source.get_output_port(0), est.GetInputPort("tip_measurements"))
    builder.Connect(builder.AddSystem(ConstantVectorSource(np.zeros(6))).get_output_port(0),
                    est.GetInputPort("camera_twist"))
    builder.Connect(builder.AddSystem(ConstantValueSource(AbstractValue.Make(RigidTransform())))
                    .get_output_port(0), est.GetInputPort("camera_pose"))
    sim = Simulator(builder.Build())
    sim.AdvanceTo(0.05)
    ctx = est.GetMyContextFromRoot(sim.get_context())
    u = unpack_uncertainty(est.GetOutputPort("tip_uncertainty").Eval(ctx))
    P, accepted = u["right"]
    assert accepted == 1 and np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)
    # one measurement, 1.56 px of disparity with 2 px of noise: depth is the uncertain
    # direction
    assert np.sqrt(P[2, 2]) > 10 * np.sqrt(P[0, 0])
    assert u["left"][1] == 0 and np.allclose(u["left"][0], 0.0)


def test_a_frame_repeated_while_the_camera_moved_is_frozen():
    """Issue 29: a grabber's stuck buffer repeats the last image while the time goes on; a
    camera that moved cannot give the same image twice, so that frame is frozen (no mask),
    while a still camera's repeat (a still scene) is not."""
    from endo_drake.systems.camera_source import frozen_reason
    from endo_drake.systems.diagnostics import count_status
    image = np.random.default_rng(1).integers(0, 255, (40, 64, 3), dtype=np.uint8)
    still, moved = np.eye(4), np.eye(4)
    moved[:3, 3] = (0.002, 0.0, 0.0)  # 2 mm
    reason = frozen_reason(image, image.copy(), still, moved)
    assert reason.startswith("frozen frame") and "2.0 mm" in reason
    assert frozen_reason(image, image.copy(), still, still.copy()) == ""  # nothing moved
    other = image.copy()
    other[0, 0, 0] ^= 1
    assert frozen_reason(other, image, still, moved) == ""  # one pixel changed
    assert frozen_reason(image, None, None, moved) == ""  # the first frame
    assert frozen_reason(image, image, still, None) == ""  # the motion unknown
    frame = StereoFrame(3, 0.3, image, None, reason)
    assert check_frame(frame, 40, 64) == reason
    assert count_status(reason) == ("frozen frame", None)
    seg = ToolSegmenter(lambda bgr: np.ones(bgr.shape[:2], bool), 40, 64)
    assert seg.mask(frame).mask is None and seg.mask(frame).status == reason
