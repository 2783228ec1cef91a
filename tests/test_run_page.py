"""The run's overlay video (loop_view) and its page (run_page), checked in a real browser
where Chromium is installed."""

import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from endo_drake.loop_view import View, draw_view, write_view_video
from endo_drake.report import MeasurementRecord, RunLog, Sample
from endo_drake.run_page import write_run_page
from endo_drake.supervision import SupervisorConfig, Target
from endo_drake.vision.overlay import SIDE_COLORS
from endo_drake.vision.preprocess import CropTransform

FULL = (540, 960)  # the frame (h, w)
INTRINSICS = (240.0, 240.0, 479.5, 269.5)  # fx, fy, cx, cy of the frame
CONFIG = SupervisorConfig()


def _view(index: int, t: float) -> View:
    image = np.full((270, 480, 3), 40, np.uint8)
    ok, jpeg = cv2.imencode(".jpg", image)
    assert ok
    probability = np.zeros((256, 256), np.uint8)
    probability[100:140, 20:60] = 255  # a tool in the square's left part
    crop = CropTransform(209.5, -0.5, 541.0, 256)  # the square around the content disc
    return View(index, t, jpeg.tobytes(), FULL, probability, crop, "ok")


def _sample(t: float, tracked: bool = True) -> Sample:
    # right tool straight ahead at 8 cm (estimate and truth), left one to the side; the
    # supervisor tracks the right one's estimate (tracked=False: it has no point, e.g. stale)
    estimates = np.array([-0.03, 0.0, 0.08, 0.1, 0.0, 0.0, 0.08, 0.1])
    truth = {"right": (np.array([0.0, 0.0, 0.08]), True)}
    return Sample(t, np.zeros(4), np.zeros(3), 0.0, truth, "tracking", Target.RIGHT, 0.5,
                  0.08, np.zeros(3), estimates,
                  tracked_s=np.array([0.0, 0.0, 0.08]) if tracked else None)


def test_the_view_shows_mask_tips_zones_estimate_and_truth():
    view = _view(3, 0.5)
    measurement = MeasurementRecord(0.84, 0.5, 3, "ok", [("left", (300.0, 400.0))], FULL)
    out = draw_view(view, measurement, _sample(0.5), CONFIG, INTRINSICS, 1.0)
    assert out.shape == (270, 480, 3)
    # the mask's square pixels (120, 40) -> frame (209.5 + 40.5 * 541 / 256, ...) / 2
    k = 541.0 / 256.0
    mx, my = round((209.5 + 40.5 * k) / 2), round((-0.5 + 120.5 * k) / 2)
    assert out[my, mx, 0] > 120 and out[my, mx, 2] > 120  # purple over the grey
    assert tuple(out[200, 150]) == tuple(int(c) for c in SIDE_COLORS["left"])  # the tip
    # zone A's ring: radius 0.4 * fx * tan(60 deg) / 2 px around the centre
    r = 0.4 * 240.0 * CONFIG.image_radius / 2
    ring = out[round(269.5 / 2), round(479.5 / 2 + r)]
    assert ring[1] > 150 and ring[2] < 120  # green
    # the right tool's estimate and truth at the centre: white ring and cross
    centre = out[135, 240]
    assert centre.min() > 200
    # the white ring is the point the supervisor acts on (Sample.tracked_s): none without it,
    # though the EKF's estimate of the side is still drawn
    assert out[135, 249].min() > 200
    untracked = draw_view(view, measurement, _sample(0.5, tracked=False), CONFIG, INTRINSICS,
                          1.0)
    assert untracked[135, 249].min() < 150
    assert untracked[135, 246].max() > 150  # the right estimate's ring in its side colour
    # no sample: no estimate, still a picture
    bare = draw_view(view, None, None, CONFIG, INTRINSICS, 1.0)
    assert bare[135, 240].max() < 120


def test_the_video_has_a_frame_per_view(tmp_path):
    views = [_view(i, i / 9.0) for i in range(12)]
    log = RunLog()
    log.samples = [_sample(k / 50.0) for k in range(80)]
    path = write_view_video(views, log, CONFIG, INTRINSICS, tmp_path / "view", 9.0, 1.0)
    assert path.suffix in (".webm", ".avi")
    capture = cv2.VideoCapture(str(path))
    frames = 0
    while capture.read()[0]:
        frames += 1
    assert frames == 12
    assert write_view_video([], log, CONFIG, INTRINSICS, tmp_path / "none", 9.0, 1.0) is None


def _report():
    return {"loop": {"oracle": "vision", "method": "hybrid", "plant": "arm"}, "seed": 4}


def test_the_page_links_what_the_folder_has(tmp_path):
    cv2.imwrite(str(tmp_path / "zone_presence.png"), np.full((50, 80, 3), 200, np.uint8))
    (tmp_path / "replay.html").write_text("<html></html>")
    page = write_run_page(tmp_path, _report(), "zone presence <of> the tip")
    text = page.read_text()
    assert 'href="replay.html"' in text and 'src="zone_presence.png"' in text
    assert "zone presence &lt;of&gt; the tip" in text  # the summary, escaped
    assert "tip_path_3d.png" not in text and "<video" not in text  # absent files: no links
    assert "seed 4" in text


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium (apt-get install chromium)")
def test_the_page_in_a_browser_plays_the_video_and_shows_the_plots(tmp_path):
    log = RunLog()
    log.samples = [_sample(k / 50.0) for k in range(80)]
    write_view_video([_view(i, i / 9.0) for i in range(12)], log, CONFIG, INTRINSICS,
                     tmp_path / "view", 9.0, 1.0)
    cv2.imwrite(str(tmp_path / "zone_presence.png"), np.full((50, 80, 3), 200, np.uint8))
    page = write_run_page(tmp_path, _report(), "summary")
    flags = [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             "--mute-audio", "--window-size=1100,1400", "--virtual-time-budget=5000"]
    dom = subprocess.run([*flags, "--dump-dom", page.as_uri()], capture_output=True, text=True,
                         timeout=120, check=False).stdout
    duration = re.search(r'data-duration="([0-9.]+)"', dom)
    assert duration is not None, "the browser did not load the video"
    assert 1.0 < float(duration.group(1)) < 1.6  # 12 frames at 9 per second
    assert 'data-loaded="1"' in dom  # the plot
    shot = tmp_path / "page.png"
    subprocess.run([*flags, f"--screenshot={shot}", page.as_uri()], capture_output=True,
                   timeout=120, check=False)
    picture = cv2.imread(str(shot))
    assert picture is not None and picture.std() > 10  # text, a video, a plot: not blank
