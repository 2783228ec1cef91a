"""`endo-drake bench`: timings and peak memory of every stage and of the whole loop.

Each stage runs in a fresh process (so that its peak resident memory is its own): a warm-up,
then timed runs; we report the median, p90 and max (seconds) and the process's peak RSS (MB,
imports included). Vision stages run with OpenCV on one thread and torch at its default
threads. Each stage also checks its output (tips found, finite 3D positions, ...): a stage
whose output is wrong fails the bench.

Stages (the JSON maps each name to {"median_s", "p90_s", "max_s", "peak_rss_mb"}):
- machine_reference: a fixed workload of the loops' kind (small numpy products and Python
  arithmetic) that no change of ours touches: it tells a slow machine from a slow change
  between runs (this shared machine's speed varies by a third from one run to the next).
- preprocess_interleaved_1080p: a 1920x540 row-interleaved grab -> the segmentation area
  found at 480 px -> the rectified left square at 256x256 (`InterleavedRectifier`; the
  full-resolution pixels stereo needs are made later, per tip).
- segmentation_compact_256 / segmentation_paper_256: the shipped inference path;
  segmentation_compact_bn_relu_256: the same compact U-Net with Conv-BN-ReLU blocks, the
  BatchNorm folded (unet_endovis15.pt's architecture).
- mask_to_tips_256: tooltips.localize on synthetic masks; skeleton_graph_256: its graph step.
- stereo_two_tips_1080p: NCC of two tips on rectified 1920x1080 views, the search bounded by
  the depth range.
- ekf_step, servo_step, fixture_damping (the holder controller's inertia and damping).
- frame_to_measurement: a rendered 1920x540 interleaved frame of the default scene -> the
  tips' 3D positions (`FrameToMeasurement.interleaved`).
- track_720x576: `endo-drake track` per frame of a 720x576 MJPG video (the rendered frame's
  left view) without overlays: decoding, segmentation area, U-Net, localization at 256 and
  the tip EKF (`vision.track.Tracker.step`); the issue's target is 25 frames/s (40 ms).
- closed_loop_vision / closed_loop_oracle_arm / closed_loop_oracle_ideal: `simulate` (the
  `endo-drake simulate` code path; vision with its replay and plots); the unit is one
  simulated second: median_s is the wall time per simulated second over 0.5 s chunks (the
  first one left out), so the real-time factor is 1 / median_s; peak_rss_mb is the peak of
  the whole run.
- lcm_*: one message over the robot link in-process (memq://).
- baseline_*: the naive versions the shipped ones are compared to (ratios in the table).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import platform
import resource
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

__all__ = ["BASELINES", "PAPER", "StageCheckError", "machine", "main", "measure", "stages"]

#: baseline stage -> the shipped stage it is compared to
BASELINES = {
    "baseline_preprocess_full_frames": "preprocess_interleaved_1080p",
    "baseline_segmentation_paper_eager_256": "segmentation_compact_256",
    "baseline_segmentation_compact_int8_256": "segmentation_compact_256",
    "baseline_graph_sknw_networkx": "skeleton_graph_256",
    "baseline_stereo_unbounded_two_tips_1080p": "stereo_two_tips_1080p",
    "baseline_fixture_damping_pinv_cholesky": "fixture_damping",
    "baseline_frame_to_measurement_full_frames": "frame_to_measurement",
}

#: the paper's figures beside ours (seed: "Results"; DESIGN.md)
PAPER = {
    "frame_to_measurement": "110 ms (GTX Titan X, whole pipeline; 9 Hz)",
    "segmentation_paper_256": "part of the 110 ms, GPU",
    "closed_loop_vision": "the robot: real time, 9 Hz measurements, 340 ms delay",
}


class StageCheckError(RuntimeError):
    """A stage ran but its output is wrong."""


def machine() -> dict[str, str | int]:
    """CPU model, cores, library versions and threads."""
    import torch  # (the stages run in their own processes: this one stays small)
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count() or 1, "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "opencv": cv2.__version__,
            "python": platform.python_version()}


def _peak_rss_mb() -> float:
    """This process's peak resident memory, MB: VmHWM (of this program only; getrusage's
    maxrss also keeps the parent's memory from before the stage process's exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def measure(fn: Callable[[], object], repeats: int, warmup: int = 3,
            threads: int | None = 1) -> dict[str, float]:
    """Median, p90 and max wall time of fn() over `repeats` runs after `warmup` runs, with
    OpenCV limited to `threads` threads (None: its default)."""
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
    return _summary(times)


def _summary(times: list[float]) -> dict[str, float]:
    return {"median_s": float(np.median(times)), "p90_s": float(np.percentile(times, 90)),
            "max_s": float(np.max(times)), "peak_rss_mb": round(_peak_rss_mb(), 1)}


# -- inputs ------------------------------------------------------------------------------------


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.random((h // 8 + 2, w // 8 + 2)).astype(np.float32)
    img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def render_frame(folder: Path) -> None:
    """The default scene's stereo pair, rendered at 1920x1080, as the row-interleaved
    1920x540 grab of the paper's framegrabber (interleaved.png: each view's 270 rows, left on
    even rows)."""
    from pydrake.systems.analysis import Simulator

    from endo_drake.scenario import load_scenario
    from endo_drake.stations.sim import MakeSimStation, fix_inputs
    scenario = load_scenario("default", overrides={
        "surgeon.enabled": False, "station.render_scale": 1.0,
        "station.render_truth_images": False})
    station = MakeSimStation(scenario)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    fix_inputs(station, context)
    simulator.AdvanceTo(0.0)
    views = [cv2.cvtColor(station.GetOutputPort(f"{side}_image").Eval(context).data,
                          cv2.COLOR_RGBA2BGR) for side in ("left", "right")]
    grab = np.empty((540, 1920, 3), np.uint8)
    for i, view in enumerate(views):
        grab[i::2] = cv2.resize(view, (1920, 270), interpolation=cv2.INTER_AREA)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "interleaved.png"), grab)


class _Camera:
    """The rendered frame's camera: the simulated endoscope at 1920x1080 as a calibration,
    and the rendered grab (`grab`) when its folder is given."""

    def __init__(self, folder: Path | None) -> None:
        from endo_drake.scenario import load_scenario
        from endo_drake.stations.camera import camera_info
        from endo_drake.vision.content import content_from_circle
        from endo_drake.vision.preprocess import StereoCalibration
        sc = load_scenario("default")
        info = camera_info(1920, 1080, sc.endoscope.field_of_view_deg)
        K = np.array([[info.focal_x(), 0, info.center_x()], [0, info.focal_y(),
                                                               info.center_y()], [0, 0, 1]])
        self.calibration = StereoCalibration(
            (1920, 1080), K, np.zeros(5), K, np.zeros(5), np.eye(3),
            [-sc.endoscope.stereo_baseline_mm / 1000.0, 0.0, 0.0])
        self.content = content_from_circle((1080, 1920), info.center_x(), info.center_y(), 540.0)
        c = self.calibration
        self.intrinsics = (c.fx, c.fy, c.cx, c.cy, c.baseline)
        self.grab = None
        if folder is not None:
            self.grab = cv2.imread(str(folder / "interleaved.png"))
            if self.grab is None:
                raise FileNotFoundError(f"{folder}: the rendered bench frame is missing")


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise StageCheckError(what)


def _check_tips(result, n_min: int = 2) -> None:
    good = [t for t in result.tips if t.position_m is not None
            and np.all(np.isfinite(t.position_m)) and 0.02 < t.position_m[2] < 0.2]
    _check(len(good) >= n_min, f"{len(good)} tips with a 3D position in front of the scope "
                               f"(expected >= {n_min}): {result.tips}")


# -- stages ------------------------------------------------------------------------------------


def stages() -> dict[str, Callable[..., tuple[Callable[[], object], Callable[[object], None]]]]:
    """Stage name -> factory(ctx) returning (the function to time, a check of its output).
    ctx has `frame_dir` (the rendered frame), `quick` and `device`."""

    def machine_reference(ctx):
        rng = np.random.default_rng(0)
        A, v = rng.standard_normal((6, 6)), rng.standard_normal(6)

        def run():
            x, acc = v, 0.0
            for _ in range(200):
                x = A @ x
                x = x / np.linalg.norm(x)
                acc += float(x[0]) * 0.5 + math.sqrt(abs(float(x[1])))
            return acc
        return run, lambda acc: _check(math.isfinite(acc), "a finite sum")

    def preprocess(ctx):
        from endo_drake.vision.frame_to_measurement import FrameToMeasurement
        from endo_drake.vision.preprocess import InterleavedRectifier
        cam = _Camera(ctx.frame_dir)
        f2m = FrameToMeasurement(None, cam.content, rectifier=InterleavedRectifier(
            cam.calibration, (1920, 1080), 270))
        return (lambda: f2m.interleaved_square(cam.grab)[0],
                lambda out: _check(out.shape == (256, 256, 3) and out.max() > 50,
                                   f"content square {out.shape}, max {out.max()}"))

    def preprocess_full(ctx):
        from endo_drake.vision.preprocess import content_crop, split_interleaved
        cam = _Camera(ctx.frame_dir)

        def run():
            left, right = split_interleaved(cam.grab, height=1080)
            left, right = cam.calibration.rectify(left, right)
            return content_crop(left, cam.content, 256)[0], right
        return run, lambda out: _check(out[0].shape == (256, 256, 3), "content square")

    def segmentation(config_name: str, levels: int | None = None,
                     context_bins: tuple[int, ...] | None = None, block: str | None = None):
        """A named config's U-Net (random weights: the time does not depend on them), with
        `levels`, `context_bins` and `block` changed when given (the candidates and
        unet_endovis15.pt's bn_relu order, run BatchNorm-folded, in models/README.md)."""
        def factory(ctx):
            import dataclasses

            import torch

            from endo_drake.vision.segmentation import Segmenter
            from endo_drake.vision.unet import CONFIGS, UNet
            config = CONFIGS[config_name]
            config = dataclasses.replace(
                config, levels=config.levels if levels is None else levels,
                context_bins=config.context_bins if context_bins is None else context_bins,
                block=config.block if block is None else block)
            seg = Segmenter(UNet(config), device=ctx.device)
            rng = np.random.default_rng(0)
            squares = [rng.integers(0, 255, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
            sync = torch.cuda.synchronize if ctx.device == "cuda" else (lambda: None)
            if ctx.device == "cuda":  # left and right as one batch
                def run():
                    p = seg.probabilities_squares(squares)
                    sync()
                    return p
            else:
                def run():
                    return seg.probabilities_square(squares[0])
            return run, lambda p: _check(p.shape[-2:] == (256, 256) and np.all(
                (p >= 0) & (p <= 1)), f"probabilities {p.shape}")
        return factory

    def segmentation_eager(ctx):
        """The paper's U-Net in plain eager PyTorch: NCHW, float conversion in numpy."""
        import torch

        from endo_drake.vision.unet import PAPER, UNet
        model = UNet(PAPER).eval().to(ctx.device)
        img = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)

        def run():
            x = torch.from_numpy(img[..., ::-1].astype(np.float32) / 255.0)
            with torch.no_grad():
                y = model(x.permute(2, 0, 1)[None].to(ctx.device))
            return torch.softmax(y, dim=1)[0, 1].cpu().numpy()
        return run, lambda p: _check(p.shape == (256, 256), f"probabilities {p.shape}")

    def segmentation_int8(ctx):
        """The compact U-Net quantized to int8 (FX graph mode, static, the x86 engine,
        calibrated on 8 random squares): tried for speed on CPU, not used (slower)."""
        import warnings

        import torch
        from torch.ao.quantization import get_default_qconfig_mapping
        from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

        from endo_drake.vision.unet import COMPACT, UNet
        torch.backends.quantized.engine = "x86"
        x = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(0))
        with warnings.catch_warnings():  # torch.ao.quantization's deprecation notices
            warnings.simplefilter("ignore")
            prepared = prepare_fx(UNet(COMPACT).eval(), get_default_qconfig_mapping("x86"),
                                  example_inputs=(x,))
            with torch.no_grad():
                for _ in range(8):
                    prepared(torch.rand_like(x))
            model = convert_fx(prepared)
        img = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)

        def run():
            t = torch.from_numpy(np.ascontiguousarray(img[..., ::-1]).astype(np.float32) / 255.0)
            with torch.inference_mode():
                y = model(t.permute(2, 0, 1)[None].contiguous(memory_format=torch.channels_last))
            return torch.softmax(y, dim=1)[0, 1].numpy()
        return run, lambda p: _check(p.shape == (256, 256), f"probabilities {p.shape}")

    def _scenes():
        from endo_drake.vision.synthetic import random_scene
        rng = np.random.default_rng(0)
        return [random_scene(rng, (256, 256), n_tools=2) for _ in range(16)]

    def mask_to_tips(ctx):
        from endo_drake.vision.tooltips import localize
        scenes, it = _scenes(), iter(range(10**9))

        def run():
            scene = scenes[next(it) % 16]
            return localize(scene.mask, scene.content)
        return run, lambda inst: _check(any(i.tips for i in inst), "no tips in a 2-tool mask")

    def _skeletons():
        from endo_drake.vision.skeleton_graph import skeletonize_mask
        return [skeletonize_mask(s.mask) for s in _scenes()]

    def skeleton_graph(ctx):
        from endo_drake.vision.skeleton_graph import build_graph
        skeletons, it = _skeletons(), iter(range(10**9))
        return (lambda: build_graph(skeletons[next(it) % 16]),
                lambda g: _check(len(g.pos) >= 2, f"{len(g.pos)} graph nodes"))

    def graph_sknw(ctx):
        import sknw
        skeletons, it = _skeletons(), iter(range(10**9))
        return (lambda: sknw.build_sknw(skeletons[next(it) % 16].astype(np.uint16)),
                lambda g: _check(g.number_of_nodes() >= 2, "sknw graph nodes"))

    def stereo(bounded: bool):
        def factory(ctx):
            from endo_drake.vision.stereo import match_disparity
            left = cv2.cvtColor(_textured(1080, 1920), cv2.COLOR_GRAY2BGR)
            right = cv2.warpAffine(left, np.float32([[1, 0, -8], [0, 1, 0]]), (1920, 1080))
            pts = np.array([[900.0, 500.0], [1200.0, 600.0]])
            # the disparities of depths 1-50 cm for the simulated endoscope at 1080p
            camera = _Camera(None)
            fx, baseline = camera.intrinsics[0], camera.intrinsics[4]
            d_range = (fx * baseline / 0.5, fx * baseline / 0.01) if bounded else (0.0, None)

            def run():
                return match_disparity(left, right, pts, max_disparity=d_range[1],
                                       min_disparity=d_range[0])
            return run, lambda ds: _check(all(d.ok and abs(d.value - 8) < 0.2 for d in ds),
                                          f"disparities {ds}")
        return factory

    def ekf_step(ctx):
        from endo_drake.estimation import TipEKF, project
        ekf = TipEKF(1400, 1400, 960, 540, 0.0016, 1 / 9)
        z = project([0.01, 0.0, 0.08], 1400, 1400, 960, 540, 0.0016)
        ekf.update(z)
        twist = np.zeros(6)

        def run():
            ekf.predict(twist)
            ekf.update(z)
            return ekf.x
        return run, lambda x: _check(bool(np.all(np.isfinite(x))), "EKF state")

    def servo_step(ctx):
        from endo_drake.kinematics import EndoscopeModel
        from endo_drake.servo import tip_velocity
        model = EndoscopeModel()
        q, s, s_star = np.array([0.1, 0.05, 0.1]), np.array([0.03, 0.01, 0.07]), [0, 0, 0.08]
        return (lambda: tip_velocity("hybrid", s, s_star, q, model, 1.0),
                lambda v: _check(bool(np.all(np.isfinite(np.asarray(v[0] if isinstance(
                    v, tuple) else v, float)))), "servo velocity"))

    def fixture_damping(two_step: bool):
        def factory(ctx):
            from endo_drake.stations.fixture import (
                critical_damping,
                damped_task_inertia,
                task_inertia,
            )
            rng = np.random.default_rng(0)
            A = rng.standard_normal((6, 6))
            M_inv = np.linalg.inv(A @ A.T + 6 * np.eye(6))
            J, K = rng.standard_normal((6, 6)), np.diag([5e3, 5e3, 300, 300, 300, 2.0])
            if two_step:
                def run():
                    Lam = task_inertia(J, M_inv)
                    return Lam, critical_damping(Lam, K, 1.0)
            else:
                def run():
                    return damped_task_inertia(J, M_inv, K, 1.0)
            return run, lambda r: _check(bool(np.all(np.isfinite(r[1]))), "damping")
        return factory

    def frame_to_measurement(ctx):
        from endo_drake.vision.frame_to_measurement import FrameToMeasurement, StereoIntrinsics
        from endo_drake.vision.preprocess import InterleavedRectifier
        from endo_drake.vision.segmentation import Segmenter
        cam = _Camera(ctx.frame_dir)
        f2m = FrameToMeasurement(Segmenter.load(device=ctx.device), cam.content,
                                 StereoIntrinsics(*cam.intrinsics),
                                 InterleavedRectifier(cam.calibration, (1920, 1080), 270))
        return lambda: f2m.interleaved(cam.grab), _check_tips

    def track_720x576(ctx):
        """`endo-drake track` on a 720x576 video without overlays, per frame: decode the next
        frame (an MJPG video of the rendered frame's left view), then vision.track.Tracker
        (segmentation area, U-Net at 256, localization at 256, tip EKF)."""
        from endo_drake.vision import track
        from endo_drake.vision.segmentation import Segmenter
        cam = _Camera(ctx.frame_dir)
        view = cv2.resize(cam.grab[0::2], (1920, 1080), interpolation=cv2.INTER_LINEAR)
        left = cv2.resize(view[:, 285:1635], (720, 576), interpolation=cv2.INTER_AREA)  # 5:4
        video = Path(tempfile.mkdtemp(prefix="endo_drake_bench_")) / "track.avi"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, (720, 576))
        for k in range(16):
            writer.write(np.roll(left, k, axis=1))
        writer.release()
        tracker = track.Tracker(Segmenter.load(device=ctx.device), fps=25.0)
        state = {"frames": iter(()), "index": 0}

        def run():
            frame = next(state["frames"], None)
            if frame is None:
                state["frames"] = iter(track.open_frames(str(video)))
                frame = next(state["frames"])
            frame.index = state["index"]
            state["index"] += 1
            return tracker.step(frame)
        return run, lambda r: _check(r.status == "ok" and bool(r.instruments),
                                     f"tracked frame status {r.status!r}")

    def frame_to_measurement_full(ctx):
        """The same frame through full-resolution images: split + upsample + rectify both
        views, segment the left (its content disc searched), resize the mask back, localize
        on the full mask (pipeline.localize_frame)."""
        from endo_drake.vision.pipeline import localize_frame
        from endo_drake.vision.preprocess import split_interleaved
        from endo_drake.vision.segmentation import Segmenter
        cam = _Camera(ctx.frame_dir)
        seg = Segmenter.load(device=ctx.device)

        def run():
            left, right = cam.calibration.rectify(*split_interleaved(cam.grab, height=1080))
            return localize_frame(left, seg.predict(left), 256, right=right,
                                  intrinsics=cam.intrinsics, content=cam.content)
        return run, _check_tips

    def closed_loop(oracle: str | None, plant: str, duration: float, quick_duration: float):
        def factory(ctx):
            from endo_drake.scenario import load_scenario
            from endo_drake.simulate import simulate
            d = quick_duration if ctx.quick else duration
            out = Path(tempfile.mkdtemp(prefix="endo_drake_bench_"))
            walls: list[float] = []

            def run():
                walls.clear()
                report = simulate(load_scenario("default"), d, out, oracle=oracle,
                                  plant=plant, progress=False, replay=oracle is None,
                                  plots=oracle is None, chunk_walls=walls)
                return report, walls
            return run, lambda r: _check(r[0]["sim_time_s"] >= d - 1e-6 and len(r[1]) >= 2,
                                         f"simulated {r[0]['sim_time_s']} s of {d}")
        factory.closed_loop = True
        return factory

    def lcm_link(kind: str):
        """One message over the robot link in-process (memq://): encode, publish, handle,
        decode and check: the wall time the LCM path adds per message."""
        def factory(ctx):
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
            return run, lambda r: _check(r is not None, "decoded message")
        return factory

    return {
        "machine_reference": machine_reference,
        "preprocess_interleaved_1080p": preprocess,
        "segmentation_compact_256": segmentation("compact"),
        "segmentation_paper_256": segmentation("paper"),
        "segmentation_compact_context_256": segmentation("compact", context_bins=(1, 2, 4)),
        "segmentation_compact5_context_256": segmentation("compact", 5, (1, 2, 4)),
        "segmentation_compact_bn_relu_256": segmentation("compact", block="bn_relu"),
        "mask_to_tips_256": mask_to_tips,
        "skeleton_graph_256": skeleton_graph,
        "stereo_two_tips_1080p": stereo(True),
        "ekf_step": ekf_step,
        "servo_step": servo_step,
        "fixture_damping": fixture_damping(False),
        "frame_to_measurement": frame_to_measurement,
        "track_720x576": track_720x576,
        "closed_loop_vision": closed_loop(None, "arm", 60.0, 2.0),
        "closed_loop_oracle_arm": closed_loop("oracle-3d", "arm", 20.0, 2.0),
        "closed_loop_oracle_ideal": closed_loop("oracle-3d", "ideal", 60.0, 5.0),
        "lcm_status_message": lcm_link("status"),
        "lcm_command_message": lcm_link("command"),
        "lcm_stereo_images_480x270": lcm_link("images"),
        "baseline_preprocess_full_frames": preprocess_full,
        "baseline_segmentation_paper_eager_256": segmentation_eager,
        "baseline_segmentation_compact_int8_256": segmentation_int8,
        "baseline_graph_sknw_networkx": graph_sknw,
        "baseline_stereo_unbounded_two_tips_1080p": stereo(False),
        "baseline_fixture_damping_pinv_cholesky": fixture_damping(True),
        "baseline_frame_to_measurement_full_frames": frame_to_measurement_full,
    }


class _Context:
    def __init__(self, frame_dir: Path, quick: bool, device: str) -> None:
        self.frame_dir, self.quick, self.device = frame_dir, quick, device


def _repeats(name: str, repeats: int) -> int:
    slow = ("segmentation_paper", "baseline_segmentation_paper", "baseline_frame_to")
    return max(3, repeats // 10) if name.startswith(slow) else repeats


def _run_stage(name: str, repeats: int, frame_dir: str, quick: bool, device: str,
               queue) -> None:
    """In the stage's own process: build, time, check; put (name, result or error)."""
    try:
        factory = stages()[name]
        ctx = _Context(Path(frame_dir), quick, device)
        run, check = factory(ctx)
        if getattr(factory, "closed_loop", False):
            result = run()
            check(result)
            walls = result[1][1:] or result[1]  # the first chunk is the warm-up
            timing = _summary([w / 0.5 for w in walls])
        else:
            check(run())
            timing = measure(run, _repeats(name, repeats))
        queue.put((name, timing, None))
    except Exception as e:
        queue.put((name, None, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"))


def _render_in_process(folder: Path) -> None:
    proc = multiprocessing.get_context("spawn").Process(target=render_frame, args=(folder,))
    proc.start()
    proc.join()
    if proc.exitcode != 0 or not (folder / "interleaved.png").is_file():
        raise RuntimeError(f"rendering the bench frame failed (exit code {proc.exitcode})")


def _in_process(name: str, repeats: int, frame_dir: Path, quick: bool, device: str,
                timeout_s: float) -> tuple[dict | None, str | None]:
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run_stage, args=(name, repeats, str(frame_dir), quick, device,
                                                queue))
    proc.start()
    try:
        _, timing, error = queue.get(timeout=timeout_s)
    except Exception:
        proc.kill()
        return None, f"no result within {timeout_s:.0f} s (or the process died: exit code " \
                     f"{proc.exitcode})"
    finally:
        proc.join(timeout=30)
    return timing, error


def _fmt_ms(s: float) -> str:
    return f"{1000 * s:.3f}" if s < 0.1 else f"{1000 * s:.1f}"


def table(results: dict[str, dict[str, float]]) -> str:
    """The Markdown table of the results, with the baselines' ratios and the paper's
    figures."""
    rows = ["| stage | median (ms) | p90 (ms) | max (ms) | peak RSS (MB) | paper |",
            "|---|---|---|---|---|---|"]
    for name, r in results.items():
        if name.startswith("closed_loop"):
            rows.append(f"| {name} (real-time factor {1 / r['median_s']:.2f}x) | "
                        f"{_fmt_ms(r['median_s'])} per sim s | {_fmt_ms(r['p90_s'])} | "
                        f"{_fmt_ms(r['max_s'])} | {r['peak_rss_mb']:.0f} | "
                        f"{PAPER.get(name, '')} |")
        else:
            rows.append(f"| {name} | {_fmt_ms(r['median_s'])} | {_fmt_ms(r['p90_s'])} | "
                        f"{_fmt_ms(r['max_s'])} | {r['peak_rss_mb']:.0f} | "
                        f"{PAPER.get(name, '')} |")
    ratios = [f"| {base} / {shipped} | "
              f"{results[base]['median_s'] / results[shipped]['median_s']:.1f}x |"
              for base, shipped in BASELINES.items() if base in results and shipped in results]
    if ratios:
        rows += ["", "| baseline / shipped (medians) | ratio |", "|---|---|", *ratios]
    return "\n".join(rows)


def main(json_path: Path | None = None, repeats: int = 200, quick: bool = False,
         device: str = "cpu", only: list[str] | None = None, timeout_s: float = 900.0
         ) -> dict[str, dict[str, float]]:
    """Time every stage (or `only` those), each in its own process; print the machine and the
    table; write the JSON (and the table as Markdown beside it) if asked.

    Raises:
        RuntimeError: a stage failed or its output was wrong (all stages still run).
        ValueError: an unknown stage name.
    """
    names = list(stages())
    if only:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ValueError(f"unknown stage(s) {', '.join(unknown)}; the stages: "
                             f"{', '.join(names)}")
        names = [n for n in names if n in only]
    if device == "cuda":
        import torch
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda: this torch has no CUDA device "
                               "(torch.cuda.is_available() is False)")
    if quick:
        repeats = min(repeats, 5)
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} "
          f"({info['torch_threads']} threads), OpenCV {info['opencv']} (1 thread in the "
          f"vision stages), Python {info['python']}, device {device}"
          + (" (quick: timings are not figures)" if quick else ""))
    results, errors = {}, {}
    with tempfile.TemporaryDirectory(prefix="endo_drake_bench_frame_") as frame_dir:
        print("  rendering the bench frame (1920x1080, default scene) ...", file=sys.stderr,
              flush=True)
        _render_in_process(Path(frame_dir))
        for i, name in enumerate(names):
            t0 = time.perf_counter()
            print(f"  [{i + 1}/{len(names)}] {name} ...", end="", file=sys.stderr, flush=True)
            timing, error = _in_process(name, repeats, Path(frame_dir), quick, device,
                                        timeout_s)
            print(f" {time.perf_counter() - t0:.1f} s" + (" FAILED" if error else ""),
                  file=sys.stderr, flush=True)
            if error:
                errors[name] = error
            else:
                results[name] = timing
    text = table(results)
    print(text)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(results, indent=2) + "\n")
        md = json_path.with_suffix(".md")
        md.write_text(f"machine: {info}\n\n{text}\n")
        print(f"json: {json_path}\ntable: {md}")
    if errors:
        for name, error in errors.items():
            print(f"stage {name} failed: {error}", file=sys.stderr)
        raise RuntimeError(f"{len(errors)} stage(s) failed: {', '.join(errors)}")
    return results
