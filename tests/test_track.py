"""`endo-drake track`: the loop's perception on recorded frames (vision.track), end to end on
synthetic stereo frames with a colour segmenter, on a few frames of each real set, and its
errors."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from endo_drake.analysis import track_eval
from endo_drake.cli import main
from endo_drake.estimation import EstimatorState, TipEKF
from endo_drake.paths import REALDATA_DIR
from endo_drake.vision import track
from endo_drake.vision.frame_to_measurement import StereoIntrinsics
from endo_drake.vision.synthetic import draw_tool

ENDOVIS = REALDATA_DIR / "endovis15-robotic"
DVRK = REALDATA_DIR / "dvrk-stereo-tips"
CHOLEC = REALDATA_DIR / "cholecseg8k-video01"
K = StereoIntrinsics(500.0, 500.0, 320.0, 240.0, 0.005)
DISPARITY = 25  # px: the whole scene at fx * baseline / 25 = 0.1 m


class ColourSegmenter:
    """A segmenter for the tests: tool = strongly blue pixels (the frames draw it so)."""

    model = SimpleNamespace(config=SimpleNamespace(input_size=256))

    def probabilities_square(self, square_bgr):
        b, g, r = (square_bgr[..., i].astype(int) for i in range(3))
        return ((b > 150) & (g < 100) & (r < 100)).astype(np.float32)


def stereo_frame(shift: int = 0, rng_seed: int = 0):
    """A textured 640x480 scene with one tool (blue) entering from the right; the right view
    sees every point DISPARITY px further left. Returns left, right and the tool's true tip."""
    rng = np.random.default_rng(rng_seed)
    texture = cv2.resize(rng.integers(60, 200, (160, 240, 3), dtype=np.uint8), (640 + 80, 480),
                         interpolation=cv2.INTER_LINEAR)
    texture[..., 0] //= 2  # never the tool's blue
    mask = np.zeros((480, 640 + 80), np.uint8)
    tool = draw_tool(mask, "right", (715, 200 + shift), (440, 260 + shift), 40, 50, 16,
                     0.0)
    scene = texture.copy()
    shade = texture[mask > 0].astype(int)  # a textured blue tool (NCC needs texture)
    scene[mask > 0] = np.column_stack([110 + shade[:, 1] * 2 // 3, shade[:, 1] // 3,
                                       shade[:, 2] // 3]).astype(np.uint8)
    left = np.ascontiguousarray(scene[:, 40:680])
    right = np.ascontiguousarray(scene[:, 40 + DISPARITY:640 + 40 + DISPARITY])
    tip = (tool.tips[0][0] - 40, tool.tips[0][1])
    return left, right, tip


def write_pairs(folder: Path, n: int = 4) -> list:
    (folder / "left").mkdir(parents=True)
    (folder / "right").mkdir()
    tips = []
    for i in range(n):
        left, right, tip = stereo_frame(shift=0, rng_seed=i)
        cv2.imwrite(str(folder / "left" / f"{i:03d}.png"), left)
        cv2.imwrite(str(folder / "right" / f"{i:03d}.png"), right)
        tips.append(tip)
    return tips


def test_tracker_gives_tips_3d_and_a_converging_estimate(tmp_path):
    tips = write_pairs(tmp_path, n=6)
    source = track.open_frames(str(tmp_path / "left"), str(tmp_path / "right"))
    tracker = track.Tracker(ColourSegmenter(), K, fps=10.0)
    summary = track.run_track(source, tracker, tmp_path / "out", overlay=True)
    data = json.loads((tmp_path / "out" / "tips.json").read_text())
    assert summary["frames"] == 6 and summary["frames_with_tips"] == 6
    assert summary["detections"] == {"left": 0, "right": 6}
    z_true = K.fx * K.baseline / DISPARITY
    for frame, tip in zip(data["frames"], tips, strict=True):
        assert frame["status"] == "ok"
        (inst,) = frame["instruments"]
        assert inst["side"] == "right" and inst["entry"][0] > 600
        (xy,), (xyz,) = inst["tips"], inst["tips_xyz_m"]
        assert math.dist(xy, tip) < 0.025 * 640
        assert abs(xyz[2] - z_true) < 0.03 * z_true
        # x, y by the pinhole model from the same tip
        assert abs(xyz[0] - (xy[0] - K.cx) * xyz[2] / K.fx) < 1e-3
    est = data["frames"][-1]["estimates"]
    assert est["left"] is None and abs(est["right"][2] - z_true) < 0.03 * z_true
    assert data["frames"][1]["time_s"] == pytest.approx(0.1)
    # the overlay video has every frame, at the frames' size
    cap = cv2.VideoCapture(summary["overlay"])
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6 and cap.get(cv2.CAP_PROP_FRAME_WIDTH) == 640
    text = (tmp_path / "out" / "summary.txt").read_text()
    assert "frames: 6 (6 with tips" in text and "segmentation" in text


def test_a_bad_frame_is_reported_and_the_run_goes_on(tmp_path):
    write_pairs(tmp_path, n=4)
    (tmp_path / "left" / "001.png").write_bytes(b"not a png")
    source = track.open_frames(str(tmp_path / "left"), str(tmp_path / "right"))
    tracker = track.Tracker(ColourSegmenter(), K, fps=10.0)
    summary = track.run_track(source, tracker, tmp_path / "out", overlay=False)
    data = json.loads((tmp_path / "out" / "tips.json").read_text())
    statuses = [f["status"] for f in data["frames"]]
    assert statuses[0] == statuses[2] == statuses[3] == "ok"
    assert "unreadable image" in statuses[1] and "001.png" in statuses[1]
    assert summary["status"] == {"ok": 3, "failed": 1}
    assert summary["failed_frames"][0]["index"] == 1
    assert "failed frame 1" in (tmp_path / "out" / "summary.txt").read_text()
    # the EKF only predicted over the bad frame: the estimate is still there
    assert data["frames"][1]["estimates"]["right"] is not None


def test_track_errors_name_the_file_and_frame(tmp_path, capsys):
    write_pairs(tmp_path, n=3)
    (tmp_path / "short").mkdir()
    for name in ("000.png", "001.png"):
        (tmp_path / "short" / name).write_bytes((tmp_path / "right" / name).read_bytes())
    (tmp_path / "empty").mkdir()
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({"image_size": [320, 240], "K1": np.eye(3).tolist(),
                                 "D1": [0] * 5, "K2": np.eye(3).tolist(), "D2": [0] * 5,
                                 "R": np.eye(3).tolist(), "T_m": [-0.005, 0, 0]}))
    out = str(tmp_path / "out")
    cases = [
        (["--right", str(tmp_path / "short")], "2 frames, fewer than the 3"),
        (["--rectified", "500,500,320"], "FX,FY,CX,CY,BASELINE_M"),
        (["--right", str(tmp_path / "right"), "--calibration", str(calib)],
         "the calibration is for 320x240 frames"),
    ]
    for extra, message in cases:
        assert main(["track", str(tmp_path / "left"), *extra, "--out", out]) == 2, extra
        assert message in capsys.readouterr().err, extra
    with pytest.raises(SystemExit) as exit_:
        main(["track", str(tmp_path / "left"), "--every", "0", "--out", out])
    assert exit_.value.code == 2 and "--every: must be in 1.." in capsys.readouterr().err
    assert main(["track", str(tmp_path / "empty"), "--out", out]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["track", str(tmp_path / "nothing.avi"), "--out", out]) == 2
    assert "no such file" in capsys.readouterr().err


def test_right_video_shorter_than_the_left_is_an_error_at_its_end(tmp_path):
    """Video counts can be unknown: a right source that ends first is named with the frame."""
    write_pairs(tmp_path, n=3)
    source = track.open_frames(str(tmp_path / "left"), str(tmp_path / "right"))
    source.right.paths = source.right.paths[:2]
    source.right.count = None
    with pytest.raises(track.TrackError, match=r"ends at frame 2 \(002.png\)"):
        track.run_track(source, track.Tracker(ColourSegmenter(), K), tmp_path / "out",
                        overlay=False)


def test_interleaved_grabs_are_split_and_tracked(tmp_path):
    left, right, _ = stereo_frame()
    grab = np.empty((480, 640, 3), np.uint8)
    grab[0::2], grab[1::2] = left[0::2], right[0::2]  # each view's even rows
    video = tmp_path / "grabs.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10, (640, 480))
    if not writer.isOpened():
        pytest.skip("OpenCV has no lossless FFV1 encoder here")
    for _ in range(3):
        writer.write(grab)
    writer.release()
    out = tmp_path / "out"
    assert main(["track", str(video), "--interleaved", "--rectified",
                 f"{K.fx},{K.fy},{K.cx},{K.cy},{K.baseline}", "--out", str(out),
                 "--no-overlay", "--weights", "models/unet_compact.pt"]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert [f["source"] for f in data["frames"]] == ["grabs.avi:0", "grabs.avi:1",
                                                       "grabs.avi:2"]
    assert all(f["status"] in ("ok", "no tips") for f in data["frames"])


def test_estimator_state_counts_what_it_could_not_use():
    est = EstimatorState({s: TipEKF(500, 500, 320, 240, 0.005, 0.1) for s in ("left", "right")})
    est.step(np.zeros(6), None, 0, {"right": np.array([300.0, 200.0, 25.0]), "left": None})
    assert est.counts["accepted"] == 1 and est.counts["no disparity"] == 1
    est.step(np.full(6, np.nan), None, 1, {})
    assert est.counts["bad inputs"] == 1
    (right, age), left = est.estimates()["right"], est.estimates()["left"]
    assert left is None and right[2] == pytest.approx(0.1, rel=1e-3) and age > 0
    est.step(np.zeros(6), None, 1, {"right": np.array([300.0, 200.0, 25.0])})
    assert est.counts["frames"] == 2  # the same frame is not used twice


def test_score_track_matches_frames_to_clicks(tmp_path):
    clicks = tmp_path / "tips.json"
    clicks.write_text(json.dumps({"frames": {
        "0000": [{"side": "left", "tips": [[100, 100], [104, 100]]}],  # closed: one tip
        "0001": [{"side": "left", "tips": [[100, 100], [160, 100]]}]}}))
    run = {"frames": [
        {"index": 0, "source": "v.avi:0", "instruments": [{"side": "left",
                                                           "tips": [[110, 100]]}]},
        {"index": 1, "source": "v.avi:1", "instruments": [{"side": "left",
                                                           "tips": [[100, 130]]}]},
        {"index": 2, "source": "v.avi:2", "instruments": []}]}
    s = track_eval.score_track(run, clicks, 720)
    assert (s["tp"], s["fp"], s["fn"]) == (1, 1, 2)
    assert s["frames_scored"] == 2 and s["frames_without_clicks"] == 1
    assert s["frames_with_a_correct_tip"] == 0.5
    # --truth-shift -1: frame k against the clicks of frame k - 1 (frame 1's tip at 100, 130
    # is 30 px off frame 0's click; frame 2 has frame 1's clicks and no tip)
    s = track_eval.score_track(run, clicks, 720, shift=-1)
    assert s["truth_shift"] == -1 and s["frames_scored"] == 2 and s["frames_without_clicks"] == 1
    assert (s["tp"], s["fp"], s["fn"]) == (0, 1, 3)
    named = {"frames": [{"index": 0, "source": "a.png", "instruments": []}]}
    with pytest.raises(ValueError, match="needs video frames"):
        track_eval.score_track(named, clicks, 720, shift=1)


def test_offset_ious_find_a_truth_drawn_on_frames_two_steps_ahead():
    """A bar moving 3 px a frame; the 'truth' of frame t is the bar of frame t + 2: the
    prediction of frame t matches the truth of frame t - 2 best."""
    from endo_drake.analysis.segmentation_eval import offset_ious
    frames = np.zeros((20, 40, 80), bool)
    for t in range(20):
        frames[t, 10:30, 3 * t: 3 * t + 12] = True
    predicted, truth = frames[:18], frames[2:]
    by_offset = offset_ious(predicted, truth, 3)
    assert set(by_offset) == set(range(-3, 4))
    assert max(by_offset, key=by_offset.get) == -2 and by_offset[-2] == 1.0
    assert by_offset[0] < 0.7


# -- real sets ---------------------------------------------------------------------------------

@pytest.mark.skipif(not (ENDOVIS / "dataset2" / "video.avi").is_file(),
                    reason="../shared/realdata/endovis15-robotic is not here")
def test_track_cli_on_endovis_video(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["track", str(ENDOVIS / "dataset2" / "video.avi"), "--weights",
                 "models/unet_endovis15.pt", "--every", "75", "--out", str(out)]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert [f["index"] for f in data["frames"]] == [0, 75, 150, 225, 300]
    assert data["frames"][1]["source"] == "video.avi:75"
    assert data["frames"][1]["time_s"] == pytest.approx(3.0)
    assert sum(f["status"] == "ok" for f in data["frames"]) >= 4
    assert all(i["tips_xyz_m"] is None for f in data["frames"] for i in f["instruments"])
    assert any(p.name.startswith("overlay.") for p in out.iterdir())
    s = track_eval.score_track(data, ENDOVIS / "dataset2" / "tips.json", 720)
    assert s["frames_with_a_correct_tip"] >= 0.8  # the model trained on this video
    assert "frames: 5" in capsys.readouterr().out


@pytest.mark.skipif(not (DVRK / "annotations.json").is_file(),
                    reason="../shared/realdata/dvrk-stereo-tips is not here")
def test_track_cli_on_dvrk_pairs_gives_3d(tmp_path):
    cal = json.loads((DVRK / "annotations.json").read_text())["calibration"]
    out = tmp_path / "out"
    rect = f"{cal['fx']},{cal['fy']},{cal['cx']},{cal['cy']},{cal['baseline_m']}"
    assert main(["track", str(DVRK / "images" / "0[2-4]_left.jpg"), "--right",
                 str(DVRK / "images" / "0[2-4]_right.jpg"), "--rectified", rect,
                 "--out", str(out), "--no-overlay"]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert data["frames"][0]["source"] == "02_left.jpg|02_right.jpg"
    depths = [xyz[2] for f in data["frames"] for i in f["instruments"]
              for xyz in (i["tips_xyz_m"] or [])]
    assert depths and all(0.05 < z < 0.3 for z in depths)  # the pairs are ~0.1-0.2 m away


@pytest.mark.skipif(not (DVRK / "annotations.json").is_file(),
                    reason="../shared/realdata/dvrk-stereo-tips is not here")
def test_the_shaft_width_check_holds_on_the_dvrk_pairs(tmp_path):
    """--shaft-diameter-mm on real da Vinci frames: with the instrument's 8 mm the stereo
    depths stand (the width and the NCC agree); told 4 mm (each tip twice as near as the
    width says), every disparity is refused."""
    cal = json.loads((DVRK / "annotations.json").read_text())["calibration"]
    rect = f"{cal['fx']},{cal['fy']},{cal['cx']},{cal['cy']},{cal['baseline_m']}"
    depths = {}
    for mm in ("8", "4"):
        out = tmp_path / mm
        assert main(["track", str(DVRK / "images" / "0[2-6]_left.jpg"), "--right",
                     str(DVRK / "images" / "0[2-6]_right.jpg"), "--rectified", rect,
                     "--shaft-diameter-mm", mm, "--out", str(out), "--no-overlay"]) == 0
        data = json.loads((out / "tips.json").read_text())
        assert data["inputs"]["shaft_diameter_mm"] == float(mm)
        depths[mm] = [xyz[2] for f in data["frames"] for i in f["instruments"]
                      for xyz in (i["tips_xyz_m"] or []) if xyz is not None]
    assert len(depths["8"]) >= 4 and all(0.05 < z < 0.3 for z in depths["8"])
    assert depths["4"] == []


@pytest.mark.skipif(not (CHOLEC / "frames").is_dir(),
                    reason="../shared/realdata/cholecseg8k-video01 is not here")
def test_track_cli_on_cholecseg8k_frames(tmp_path):
    out = tmp_path / "out"
    assert main(["track", str(CHOLEC / "frames" / "*_0[0-4]*.png"), "--out", str(out),
                 "--fps", "25"]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert data["frames"] and all(f["status"] in ("ok", "no tips") for f in data["frames"])


def _dataset2_snippet(folder: Path, frames: int = 6, masks: tuple[int, ...] = ()) -> Path:
    """The first frames of dataset2 as a lab's own video would be laid out: video.avi, its
    clicks in tips.json and the masks of the frames `masks` in masks/."""
    import shutil
    cap = cv2.VideoCapture(str(ENDOVIS / "dataset2" / "video.avi"))
    writer = cv2.VideoWriter(str(folder / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25,
                             (720, 576))
    for _ in range(frames):
        writer.write(cap.read()[1])
    writer.release()
    (folder / "masks").mkdir(exist_ok=True)
    for k in masks:
        shutil.copy(ENDOVIS / "dataset2" / "masks" / f"{k:04d}.png", folder / "masks")
    clicks = json.loads((ENDOVIS / "dataset2" / "tips.json").read_text())
    (folder / "tips.json").write_text(json.dumps(
        {"frames": {f"{k:04d}": clicks["frames"][f"{k:04d}"] for k in range(frames)}}))
    return folder / "video.avi"


@pytest.mark.skipif(not (ENDOVIS / "dataset2" / "video.avi").is_file(),
                    reason="../shared/realdata/endovis15-robotic is not here")
def test_evaluate_track_cli_scores_a_video_against_its_clicks(tmp_path, capsys):
    """Six frames of dataset2 with their clicks."""
    _dataset2_snippet(tmp_path)
    out, report = tmp_path / "out", tmp_path / "score.json"
    assert main(["evaluate", "track", "--data", str(tmp_path / "video.avi"), "--weights",
                 "models/unet_endovis15.pt", "--out", str(out), "--json", str(report),
                 "--no-overlay"]) == 0
    (row,) = json.loads(report.read_text())["sets"].values()
    assert row["frames"] == 6 and row["tips"]["frames_scored"] == 6
    assert row["tips"]["frames_with_a_correct_tip"] >= 5 / 6
    assert "tips precision" in capsys.readouterr().out


@pytest.mark.skipif(not (ENDOVIS / "dataset2" / "video.avi").is_file(),
                    reason="../shared/realdata/endovis15-robotic is not here")
def test_evaluate_track_with_the_true_masks(tmp_path, capsys):
    """--true-masks: the video's own masks in place of the segmenter (the localizer's share
    of the error); a missing mask is that frame's status, the run goes on."""
    _dataset2_snippet(tmp_path, masks=(0, 1, 2, 4, 5))
    out, report = tmp_path / "out", tmp_path / "score.json"
    assert main(["evaluate", "track", "--data", str(tmp_path / "video.avi"), "--true-masks",
                 "--out", str(out), "--json", str(report), "--no-overlay"]) == 0
    doc = json.loads(report.read_text())
    (row,) = doc["sets"].values()
    assert doc["weights"] == row["weights"] == "true masks"
    assert row["tips"]["precision"] >= 0.9 and row["tips"]["frames_with_a_correct_tip"] >= 4 / 6
    frames = json.loads((out / "tips.json").read_text())["frames"]
    assert "0003.png" in frames[3]["status"] and frames[3]["instruments"] == []
    assert [f["index"] for f in row["failed_frames"]] == [3]
    assert "1 of 6 frames failed, scored as without tips (the first: frame 3" in \
        capsys.readouterr().out
    assert all(f["status"] == "ok" for k, f in enumerate(frames) if k != 3)
    capsys.readouterr()
    assert main(["evaluate", "track", "--data", str(tmp_path / "video.avi"), "--true-masks",
                 "--weights", "models/unet_endovis15.pt", "--out", str(out)]) == 2
    assert "--weights has no use" in capsys.readouterr().err
    with pytest.raises(track.TrackError, match="interleaved"):
        track.Tracker(ColourSegmenter(), rectifier=object(), masks=lambda f: None)
    with pytest.raises(track.TrackError, match="calibration"):
        track.Tracker(ColourSegmenter(), calibration=object(), masks=lambda f: None)
    # a folder without masks of frame numbers is refused before the run, a mask of another
    # size names its file and frame
    (tmp_path / "nomasks").mkdir()
    with pytest.raises(track.TrackError, match="no masks named by frame number"):
        track.mask_folder(tmp_path / "nomasks")
    cv2.imwrite(str(tmp_path / "nomasks" / "0000.png"), np.zeros((10, 12), np.uint8))
    read = track.mask_folder(tmp_path / "nomasks")
    frame = track.StereoFrame(0, "v.avi:0", np.zeros((20, 30, 3), np.uint8), None)
    with pytest.raises(track.TrackError, match=r"0000.png: mask 12x10 for frame 0 of 30x20"):
        read(frame)


@pytest.mark.skipif(not (DVRK / "annotations.json").is_file(),
                    reason="../shared/realdata/dvrk-stereo-tips is not here")
def test_evaluate_track_on_the_dvrk_pairs_meets_the_issue(tmp_path):
    """Fully automatic: >= 45 of 50 left tips within 20 px at 720 px and 3D within 4 mm RMS
    of the robot after a rigid fit (the issue's figures; the hand clicks give 3.34 mm)."""
    r = track_eval.evaluate_dvrk(DVRK, None, tmp_path / "out", overlay=False, progress=False)
    assert r["pairs"] == 50 and r["correct"] >= 45
    assert r["rms_mm"] is not None and r["rms_mm"] <= 4.0 and r["correct_with_3d"] >= 40


def test_a_shaft_diameter_without_stereo_is_an_error(tmp_path, capsys):
    """--shaft-diameter-mm checks stereo: without the rectified camera it would check
    nothing, so it is refused, saying what is missing."""
    write_pairs(tmp_path, n=1)
    assert main(["track", str(tmp_path / "left"), "--right", str(tmp_path / "right"),
                 "--shaft-diameter-mm", "8", "--out", str(tmp_path / "out"),
                 "--no-overlay"]) == 2
    assert "--rectified or --calibration" in capsys.readouterr().err


def test_a_calibration_rectifies_the_views_and_gives_3d(tmp_path):
    """--calibration: separate views rectified by the file (an ideal parallel rig here, so
    rectifying changes nothing) and its rectified camera for the 3D tips."""
    from endo_drake.vision.preprocess import StereoCalibration
    write_pairs(tmp_path, n=2)
    Kmat = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]])
    calib = StereoCalibration((640, 480), Kmat, np.zeros(5), Kmat, np.zeros(5), np.eye(3),
                              [-K.baseline, 0.0, 0.0])
    calib.save(tmp_path / "calib.json")
    out = tmp_path / "out"
    assert main(["track", str(tmp_path / "left"), "--right", str(tmp_path / "right"),
                 "--calibration", str(tmp_path / "calib.json"), "--out", str(out),
                 "--no-overlay", "--weights", "models/unet_compact.pt"]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert data["inputs"]["calibration"] == str(tmp_path / "calib.json")
    assert len(data["frames"]) == 2
    tracker = track.Tracker(ColourSegmenter(), StereoIntrinsics(
        calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline), calibration=calib)
    track.run_track(track.open_frames(str(tmp_path / "left"), str(tmp_path / "right")),
                    tracker, tmp_path / "out2", overlay=False)
    frames = json.loads((tmp_path / "out2" / "tips.json").read_text())["frames"]
    z = [xyz[2] for f in frames for i in f["instruments"] for xyz in i["tips_xyz_m"]]
    z_true = calib.fx * calib.baseline / DISPARITY
    assert z and all(abs(v - z_true) < 0.05 * z_true for v in z)


def test_a_frame_whose_mask_is_noise_is_reported_as_such(tmp_path):
    left, right, _ = stereo_frame()
    rng = np.random.default_rng(1)
    noisy = left.copy()
    speckle = rng.random(left.shape[:2]) < 0.3
    noisy[speckle] = (230, 40, 40)  # blue specks everywhere: the segmenter's mask is noise
    (tmp_path / "left").mkdir()
    (tmp_path / "right").mkdir()
    for name, image in (("0.png", left), ("1.png", noisy)):
        cv2.imwrite(str(tmp_path / "left" / name), image)
        cv2.imwrite(str(tmp_path / "right" / name), right)
    source = track.open_frames(str(tmp_path / "left"), str(tmp_path / "right"))
    summary = track.run_track(source, track.Tracker(ColourSegmenter(), K), tmp_path / "out",
                              overlay=False)
    data = json.loads((tmp_path / "out" / "tips.json").read_text())
    assert [f["status"] for f in data["frames"]] == ["ok", "mask is noise"]
    assert data["frames"][1]["instruments"] == []
    assert summary["status"] == {"ok": 1, "mask is noise": 1}
    assert "1 with a mask of noise" in (tmp_path / "out" / "summary.txt").read_text()


@pytest.mark.skipif(not (DVRK / "annotations.json").is_file(),
                    reason="../shared/realdata/dvrk-stereo-tips is not here")
def test_completed_masks_give_the_wide_dvrk_shafts_tips(tmp_path):
    """`track` (its mask completion on by default) on real dVRK pairs 13, 15 and 16, with a
    file fine-tuned on the loop's thin, far shafts (compact5_thin), which marks the wide,
    near black shaft in a few strips: no tip within 17.8 px (20 at 720) of the click with
    `--no-complete-masks`, all three with the completion."""
    ann = json.loads((DVRK / "annotations.json").read_text())
    cal, clicks = ann["calibration"], {p["pair"]: p["tip_left_px"] for p in ann["pairs"]}
    rect = f"{cal['fx']},{cal['fy']},{cal['cx']},{cal['cy']},{cal['baseline_m']}"
    weights = Path(__file__).resolve().parents[1] / "models/training/compact5_thin/best.pt"
    found = {}
    for extra in (["--no-complete-masks"], []):
        out = tmp_path / ("off" if extra else "on")
        assert main(["track", str(DVRK / "images" / "1[356]_left.jpg"), "--right",
                     str(DVRK / "images" / "1[356]_right.jpg"), "--rectified", rect,
                     "--weights", str(weights), *extra, "--out", str(out),
                     "--no-overlay"]) == 0
        data = json.loads((out / "tips.json").read_text())
        assert data["inputs"]["complete_masks"] is not extra
        found[not extra] = [
            any(math.dist(t, clicks[int(f["source"][:2])]) <= 17.8
                for i in f["instruments"] for t in i["tips"]) for f in data["frames"]]
    assert found == {False: [False, False, False], True: [True, True, True]}
