"""`endo-drake bench`: timings of the stages that exist, on this machine.

Each stage runs a warm-up, then `repeats` timed runs (a tenth for the paper's large U-Net),
with OpenCV limited to one thread and torch at its default threads (channels_last); we report
the median, p90 and max (seconds) and the process's peak resident memory after the stage (MB;
it only grows). The JSON maps each stage name to {"median_s", "p90_s", "max_s",
"peak_rss_mb"}.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

__all__ = ["machine", "main", "measure", "stages"]


def machine() -> dict[str, str | int]:
    """CPU model, cores and library threads."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count() or 1, "opencv_threads": cv2.getNumThreads(),
            "python": platform.python_version()}


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux
    return kb / 1024.0


def measure(fn: Callable[[], object], repeats: int, warmup: int = 3,
            threads: int | None = None) -> dict[str, float]:
    """Median, p90 and max wall time of fn() over `repeats` runs, after `warmup` runs,
    with OpenCV limited to `threads` threads if given."""
    before = cv2.getNumThreads()
    if threads is not None:
        cv2.setNumThreads(threads)
    try:
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(before)
    return {"median_s": float(np.median(times)), "p90_s": float(np.percentile(times, 90)),
            "max_s": float(np.max(times)), "peak_rss_mb": round(_peak_rss_mb(), 1)}


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.random((h // 8 + 2, w // 8 + 2)).astype(np.float32)
    img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def stages() -> dict[str, Callable[[], Callable[[], object]]]:
    """Stage name -> a factory that prepares inputs and returns the function to time."""
    def mask_to_tips():
        from endo_drake.vision.synthetic import random_scene
        from endo_drake.vision.tooltips import localize
        rng = np.random.default_rng(0)
        scenes = [random_scene(rng, (256, 256), n_tools=2) for _ in range(16)]
        it = iter(range(10**9))
        def run():
            scene = scenes[next(it) % 16]
            return localize(scene.mask, scene.content)
        return run

    def stereo_two_tips_1080p():
        from endo_drake.vision.stereo import match_disparity
        left = cv2.cvtColor(_textured(1080, 1920), cv2.COLOR_GRAY2BGR)
        right = cv2.warpAffine(left, np.float32([[1, 0, -40], [0, 1, 0]]), (1920, 1080))
        pts = np.array([[900.0, 500.0], [1200.0, 600.0]])
        return lambda: match_disparity(left, right, pts)

    def preprocess_interleaved_1080p():
        from endo_drake.vision.content import content_from_circle
        from endo_drake.vision.preprocess import StereoCalibration, content_crop, split_interleaved
        K = np.array([[1400.0, 0, 960], [0, 1400.0, 540], [0, 0, 1]])
        calib = StereoCalibration((1920, 1080), K, np.zeros(5), K, np.zeros(5), np.eye(3),
                                  [-0.0016, 0, 0])
        frame = cv2.cvtColor(_textured(540, 1920), cv2.COLOR_GRAY2BGR)
        content = content_from_circle((1080, 1920), 960, 540, 520)

        def run():
            left, right = split_interleaved(frame, height=1080)
            left, right = calib.rectify(left, right)
            return content_crop(left, content, 256)
        return run

    def ekf_step():
        from endo_drake.estimation import TipEKF, project
        ekf = TipEKF(1400, 1400, 960, 540, 0.0016, 1 / 9)
        z = project([0.01, 0.0, 0.08], 1400, 1400, 960, 540, 0.0016)
        ekf.update(z)
        twist = np.zeros(6)

        def run():
            ekf.predict(twist)
            return ekf.update(z)
        return run

    def servo_step():
        from endo_drake.kinematics import EndoscopeModel
        from endo_drake.servo import tip_velocity
        model = EndoscopeModel()
        q, s, s_star = np.array([0.1, 0.05, 0.1]), np.array([0.03, 0.01, 0.07]), [0, 0, 0.08]
        return lambda: tip_velocity("hybrid", s, s_star, q, model, 1.0)

    def segmentation(config_name: str):
        def factory():
            import torch

            from endo_drake.vision.unet import CONFIGS, UNet
            model = UNet(CONFIGS[config_name]).eval().to(memory_format=torch.channels_last)
            x = torch.rand(1, 3, 256, 256).to(memory_format=torch.channels_last)

            def run():
                with torch.inference_mode():
                    return model(x)
            return run
        return factory

    def lcm_link(kind: str):
        """One message over the robot link in-process (memq://): encode, publish, handle,
        decode and check: the wall time the LCM path adds per message."""
        def factory():
            from pydrake.lcm import DrakeLcm

            from endo_drake.stations import link
            lcm = DrakeLcm("memq://")
            got = []
            lcm.Subscribe("BENCH", got.append)
            status = link.RobotStatus(0.0, np.array([0.0, 0.0, 0.08]), np.eye(3), np.zeros(3),
                                      np.zeros(3), np.zeros(6), np.zeros(6), np.zeros(6))
            command = link.RobotCommand(0.0, np.array([0.0, 0.0, 0.08]), np.zeros(3),
                                        np.zeros(3), 0.0, 300.0, 0)
            rng = np.random.default_rng(0)
            image = rng.integers(0, 255, (270, 480, 4), dtype=np.uint8)
            encode, decode = {
                "status": (lambda: link.encode_status(status),
                           lambda b: link.decode_status(b, 0.3)),
                "command": (lambda: link.encode_command(command),
                            lambda b: link.decode_command(b, 0.3, 0.02, 2000.0)),
                "images": (lambda: link.encode_images(image, image, 0.0), link.decode_images),
            }[kind]

            def run():
                lcm.Publish("BENCH", encode().encode(), None)
                lcm.HandleSubscriptions(0)
                return decode(got.pop())
            return run
        return factory

    return {"segmentation_compact_256": segmentation("compact"),
            "segmentation_paper_256": segmentation("paper"),
            "mask_to_tips_256": mask_to_tips, "stereo_two_tips_1080p": stereo_two_tips_1080p,
            "preprocess_interleaved_1080p": preprocess_interleaved_1080p,
            "ekf_step": ekf_step, "servo_step": servo_step,
            "lcm_status_message": lcm_link("status"), "lcm_command_message": lcm_link("command"),
            "lcm_stereo_images_480x270": lcm_link("images")}


def main(json_path: Path | None = None, repeats: int = 200) -> dict[str, dict[str, float]]:
    """Time every stage, print a table, write the JSON if asked."""
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores (stages timed with 1 OpenCV "
          f"thread), Python {info['python']}")
    results = {}
    for name, factory in stages().items():
        print(f"  {name} ...", file=sys.stderr, flush=True)
        runs = repeats if not name.startswith("segmentation_paper") else max(3, repeats // 10)
        results[name] = measure(factory(), runs, threads=1)
    print("| stage | median (ms) | p90 (ms) | max (ms) | peak RSS (MB) |")
    print("|---|---|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {1000 * r['median_s']:.3f} | {1000 * r['p90_s']:.3f} | "
              f"{1000 * r['max_s']:.3f} | {r['peak_rss_mb']:.0f} |")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(results, indent=2) + "\n")
        print(f"json: {json_path}")
    return results
