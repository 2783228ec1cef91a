"""`endo-drake localize`, `calibrate`, `bench` and the real-frame evaluation."""

import json

import cv2
import numpy as np
import pytest

from endo_drake import bench
from endo_drake.analysis import localize_eval
from endo_drake.cli import main
from endo_drake.vision.content import content_from_circle
from endo_drake.vision.synthetic import draw_tool

REAL = (localize_eval.CHOLEC_DIR / "frames").is_dir()


def write_frames(folder, n=3):
    """Frames (a bright disc) and masks with one tool each."""
    (folder / "frames").mkdir(parents=True)
    (folder / "masks").mkdir()
    truth = []
    for i in range(n):
        img = np.zeros((360, 640, 3), np.uint8)
        cv2.circle(img, (320, 180), 300, (90, 60, 170), -1)
        mask = np.zeros((360, 640), np.uint8)
        tool = draw_tool(mask, "right", (600, 140 + 10 * i), (380, 170), 30, 40, 12, 0.0)
        mask &= content_from_circle((360, 640), 320, 180, 300).mask.astype(np.uint8)
        cv2.imwrite(str(folder / "frames" / f"f{i:02d}.png"), img)
        cv2.imwrite(str(folder / "masks" / f"f{i:02d}.png"), mask * 255)
        truth.append(tool.tips[0])
    return truth


def test_localize_folder_writes_tips_and_overlays(tmp_path, capsys):
    truth = write_frames(tmp_path)
    out = tmp_path / "out"
    assert main(["localize", str(tmp_path / "frames"), "--mask", str(tmp_path / "masks"),
                 "--out", str(out)]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert len(data["frames"]) == 3
    for frame, tip in zip(data["frames"], truth, strict=True):
        (inst,) = frame["instruments"]
        assert inst["side"] == "right"
        assert np.hypot(*np.subtract(inst["tips"][0]["xy"], tip)) < 0.025 * 640
    assert len(list(out.glob("*_overlay.png"))) == 3
    assert "3 frames, 3 with tips" in capsys.readouterr().out


def test_localize_with_a_video_and_stereo(tmp_path):
    write_frames(tmp_path, n=4)
    video = tmp_path / "left.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 360))
    for p in sorted((tmp_path / "frames").iterdir()):
        writer.write(cv2.imread(str(p)))
    writer.release()
    out = tmp_path / "out"
    assert main(["localize", str(video), "--mask", str(tmp_path / "masks"), "--stereo",
                 str(tmp_path / "frames"), "--out", str(out), "--no-overlays"]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert len(data["frames"]) == 4
    tip = data["frames"][0]["instruments"][0]["tips"][0]
    assert "stereo" in tip  # an untextured disc: the reason says so
    assert not list(out.glob("*.png"))


def test_localize_without_masks_runs_the_segmenter(tmp_path, capsys):
    write_frames(tmp_path, n=2)
    out = tmp_path / "out"
    assert main(["localize", str(tmp_path / "frames"), "--out", str(out),
                 "--no-overlays"]) == 0
    data = json.loads((out / "tips.json").read_text())
    assert len(data["frames"]) == 2 and data["mask"] is None
    assert "2 frames" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--size", "100000"], "--size: must be in 0..4096"),
    (["--size", "-5"], "--size: must be in 0..4096"),
    (["--size", "10"], "must be 0 (the full frame) or 32..4096"),
    (["--overlay-every", "0"], "--overlay-every: must be in 1.."),
    (["--max-tips", "0"], "--max-tips: must be in 1..8"),
])
def test_localize_bounds_its_sizes(tmp_path, capsys, args, message):
    """Issue 29, item 6: --size 100000 exhausted the memory, --size -5 and --overlay-every 0
    gave tracebacks."""
    with pytest.raises(SystemExit) as exit_:
        main(["localize", str(tmp_path), *args])
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_localize_errors(tmp_path, capsys):
    write_frames(tmp_path, n=2)
    assert main(["localize", str(tmp_path / "frames"), "--weights", str(tmp_path / "w.pt")]) == 2
    assert "no such weights file" in capsys.readouterr().err
    assert main(["localize", str(tmp_path / "nope"), "--mask", str(tmp_path / "masks")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "few").mkdir()
    cv2.imwrite(str(tmp_path / "few" / "a.png"), np.zeros((360, 640), np.uint8))
    assert main(["localize", str(tmp_path / "frames"), "--mask", str(tmp_path / "few"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "fewer frames" in capsys.readouterr().err


def test_calibrate_cli(tmp_path, capsys):
    from test_preprocess import PATTERN, SQUARE, views
    lefts, rights = views(6)
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    for i, (a, b) in enumerate(zip(lefts, rights, strict=True)):
        cv2.imwrite(str(tmp_path / "L" / f"{i}.png"), a)
        cv2.imwrite(str(tmp_path / "R" / f"{i}.png"), b)
    out = tmp_path / "calib.json"
    assert main(["calibrate", "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
                 "--pattern", f"{PATTERN[0]}x{PATTERN[1]}", "--square-mm",
                 str(SQUARE * 1000), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert abs(data["rectified"]["baseline_m"] - 0.05) < 0.001
    assert "6/6 pairs used" in capsys.readouterr().out
    assert main(["calibrate", "--left", str(tmp_path / "L")]) == 2
    assert main(["calibrate", "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
                 "--pattern", "nine"]) == 2


def test_bench_quick_runs_every_stage_and_writes_the_contract(tmp_path):
    """CI's bench: every stage runs in its own process and its output passes its check
    (tips with 3D positions, finite states, the closed loops simulated to the end); the
    timings are reported, not asserted."""
    out = tmp_path / "bench.json"
    results = bench.main(out, quick=True)
    data = json.loads(out.read_text())
    assert set(data) == set(bench.stages()) == set(results)
    assert {"frame_to_measurement", "closed_loop_vision", "closed_loop_oracle_ideal"} <= set(data)
    assert set(bench.BASELINES) | set(bench.BASELINES.values()) <= set(data)
    for row in data.values():
        assert set(row) == {"median_s", "p90_s", "max_s", "peak_rss_mb"}
        assert 0 < row["median_s"] <= row["p90_s"] <= row["max_s"]
        assert 30 < row["peak_rss_mb"] < 4000  # each stage's own process
    table = out.with_suffix(".md").read_text()
    assert "frame_to_measurement" in table and "real-time factor" in table and "ratio" in table


def test_bench_stage_checks_and_errors(tmp_path):
    from endo_drake.vision.pipeline import FrameResult, TipMeasurement
    no_3d = FrameResult([], [TipMeasurement("left", (1.0, 2.0))], None, None, None)
    with pytest.raises(bench.StageCheckError, match="0 tips with a 3D position"):
        bench._check_tips(no_3d)
    with pytest.raises(ValueError, match="unknown stage"):
        bench.main(None, only=["no_such_stage"])
    assert main(["bench", "--stage", "no_such_stage"]) == 1


@pytest.mark.skipif(not REAL, reason="../shared/realdata/cholecseg8k-video01 is absent")
def test_real_cholecseg_frames():
    summary, per_frame = localize_eval.real_eval()
    assert summary["frames"] == 20 and len(per_frame) == 20
    iou, near = summary["iou"], summary["distance"]
    # The targets, for the paper's boxes and within 2.5 % of the width ...
    for s in (iou, near):
        assert s["precision"] >= 0.95 and s["recall"] >= 0.9
        assert s["frames_with_a_correct_tip"] >= 0.97 and s["side_accuracy"] == 1.0
    # ... and what we measure: every annotated tip within 2.5 % of the width (27 in 18
    # frames: jaws meeting in a loop, a window at a jaw's front, a hooked clip applier and a
    # tool that stops short of the border among them).
    assert (near["tp"], near["fp"], near["fn"]) == (27, 0, 0)
    names = {name for name, *_ in per_frame}
    assert {"video01_000003", "video01_000004"} <= names
    for name, _, result, tools in per_frame:
        if not tools:
            assert result.instruments == [] or name == "video01_000003"
