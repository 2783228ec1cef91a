"""`endo-drake bench`: timings and peak memory of every stage and of the whole loop.

Each stage runs in a fresh process (so that its peak resident memory is its own): a warm-up,
then timed runs; we report the median, p90 and max (seconds) and the process's peak RSS (MB,
imports included). Vision stages run with OpenCV on one thread and torch at its default
threads. Each stage also checks its output (tips found, finite 3D positions, ...): a stage
whose output is wrong fails the bench.

Each stage is a top-level setup function registered with `@stage(name)`, or with
`register(name, setup, **arguments)` for the stages one function makes with different
arguments: setup(ctx: BenchContext) builds the inputs (untimed) and returns (the function to
time, a check of its output). The table lists the shipped stages in registration order, then
the baselines (`compared_to=`) in theirs; `stages()` is that registry as {name: setup}.

Stages (the JSON maps each name to {"median_s", "p90_s", "max_s", "peak_rss_mb"}):
- machine_reference: a fixed workload of the loops' kind (small numpy products and Python
  arithmetic) that no change of ours touches: it tells a slow machine from a slow change
  between runs (this shared machine's speed varies by a third from one run to the next).
- preprocess_interleaved_1080p: a 1920x540 row-interleaved grab -> the segmentation area
  found at 480 px -> the rectified left square at 256x256 (`InterleavedRectifier`; the
  full-resolution pixels stereo needs are made later, per tip).
- segmentation_compact_256 / segmentation_paper_256: the shipped inference path;
  segmentation_compact_bn_relu_256: the same compact U-Net with Conv-BN-ReLU blocks, the
  BatchNorm folded (unet_endovis15.pt's architecture); segmentation_compact5_context_256 and
  segmentation_compact5_context_thin_256: 5 levels with the bottleneck's context, with two
  and with one convolution in the full-resolution blocks.
- mask_to_tips_256: tooltips.localize on synthetic masks; skeleton_graph_256: its graph step.
- stereo_two_tips_1080p: NCC of two tips on rectified 1920x1080 views, the search bounded by
  the depth range.
- ekf_step, servo_step, fixture_damping (the holder controller's inertia and damping).
- frame_to_measurement: a rendered 1920x540 interleaved frame of the default scene -> the
  tips' 3D positions (`FrameToMeasurement.interleaved`).
- track_720x576: `endo-drake track` per frame of a 720x576 MJPG video (the rendered frame's
  left view) without overlays: decoding, segmentation area, U-Net, localization at 256 and
  the tip EKF (`vision.track.Tracker.step`); the issue's target is 25 frames/s (40 ms);
  track_720x576_at_320: the same at 320 px (`train --input-size 320`, tried for the EndoVis'15
  files: models/README.md).
- closed_loop_vision / closed_loop_oracle_arm / closed_loop_oracle_ideal: `simulate` (the
  `endo-drake simulate` code path; vision with its replay and plots); the unit is one
  simulated second: median_s is the wall time per simulated second over 0.5 s chunks (the
  first one left out), so the real-time factor is 1 / median_s; peak_rss_mb is the peak of
  the whole run.
- lcm_*: one message over the robot link in-process (memq://).
- baseline_*: the naive versions the shipped ones are compared to (ratios in the table).
"""

from __future__ import annotations

import functools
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
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["BASELINES", "PAPER", "BenchContext", "BenchStage", "StageCheckError", "machine",
           "main", "measure", "register", "registered", "stage", "stages"]

#: the paper's figures beside ours (the paper, "Results and discussion")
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


# -- the stage registry ------------------------------------------------------------------------

#: what a stage's setup returns: (the function to time, a check of its output)
Timed = tuple[Callable[[], object], Callable[[object], None]]


@dataclass(frozen=True)
class BenchContext:
    """What a stage's setup gets: the rendered frame's folder (`frame_dir`, interleaved.png),
    `quick` (CI: short closed loops) and the torch `device` ("cpu" or "cuda")."""

    frame_dir: Path
    quick: bool
    device: str


_Context = BenchContext  # its former name


@dataclass(frozen=True)
class BenchStage:
    """A registered stage: `setup(ctx)` builds its inputs (untimed) and returns (the function
    to time, a check of its output).

    compared_to: the shipped stage a baseline is compared to (the table's ratios).
    slow: timed max(3, repeats // 10) times instead of `repeats`.
    per_sim_second: a closed loop: run once; its timings are the wall time per simulated
        second of its 0.5 s chunks (the first left out), not of calls.
    """

    name: str
    setup: Callable[[BenchContext], Timed]
    description: str
    compared_to: str | None = None
    slow: bool = False
    per_sim_second: bool = False


#: stage name -> stage, in registration order (`stages()` puts the baselines last)
_REGISTRY: dict[str, BenchStage] = {}


def register(name: str, setup: Callable[..., Timed], description: str | None = None, *,
             compared_to: str | None = None, slow: bool = False,
             per_sim_second: bool = False, **kwargs: object) -> None:
    """Register `setup` (with `kwargs` bound: one function, several stages) as the stage
    `name`; `description` defaults to the first line of setup's docstring."""
    if name in _REGISTRY:
        raise ValueError(f"bench stage {name!r} is registered twice")
    if description is None:
        description = (setup.__doc__ or "").strip().split("\n", 1)[0]
    _REGISTRY[name] = BenchStage(
        name, functools.partial(setup, **kwargs) if kwargs else setup, description,
        compared_to, slow, per_sim_second)


def stage(name: str, description: str | None = None, **options: object
          ) -> Callable[[Callable[..., Timed]], Callable[..., Timed]]:
    """Decorator: register the decorated setup function as the stage `name` (`options`:
    `register`'s keywords and the arguments bound to setup)."""
    def decorate(setup: Callable[..., Timed]) -> Callable[..., Timed]:
        register(name, setup, description, **options)
        return setup
    return decorate


def registered() -> list[BenchStage]:
    """The stages in the table's order: the shipped ones in registration order, then the
    baselines in theirs."""
    return sorted(_REGISTRY.values(), key=lambda s: s.compared_to is not None)


def stages() -> dict[str, Callable[[BenchContext], Timed]]:
    """Stage name -> setup(ctx) returning (the function to time, a check of its output), in
    the table's order. ctx has `frame_dir` (the rendered frame), `quick` and `device`."""
    return {s.name: s.setup for s in registered()}


# -- stages ------------------------------------------------------------------------------------


@stage("machine_reference")
def machine_reference(ctx: BenchContext) -> Timed:
    """A fixed workload: 200 6x6 matrix-vector products + Python arithmetic, seconds/call."""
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


@stage("preprocess_interleaved_1080p")
def preprocess(ctx: BenchContext) -> Timed:
    """A 1920x540 interleaved grab -> the rectified 256x256 left square, seconds per grab."""
    from endo_drake.vision.frame_to_measurement import FrameToMeasurement
    from endo_drake.vision.preprocess import InterleavedRectifier
    cam = _Camera(ctx.frame_dir)
    f2m = FrameToMeasurement(None, cam.content, rectifier=InterleavedRectifier(
        cam.calibration, (1920, 1080), 270))
    return (lambda: f2m.interleaved_square(cam.grab)[0],
            lambda out: _check(out.shape == (256, 256, 3) and out.max() > 50,
                               f"content square {out.shape}, max {out.max()}"))


@stage("baseline_preprocess_full_frames", compared_to="preprocess_interleaved_1080p")
def preprocess_full(ctx: BenchContext) -> Timed:
    """The grab via full frames (2x 1920x1080 rectified, 256x256 crop), seconds per grab."""
    from endo_drake.vision.preprocess import content_crop, split_interleaved
    cam = _Camera(ctx.frame_dir)

    def run():
        left, right = split_interleaved(cam.grab, height=1080)
        left, right = cam.calibration.rectify(left, right)
        return content_crop(left, cam.content, 256)[0], right
    return run, lambda out: _check(out[0].shape == (256, 256, 3), "content square")


def segmentation(ctx: BenchContext, config_name: str, levels: int | None = None,
                 context_bins: tuple[int, ...] | None = None, block: str | None = None,
                 full_res_convs: int | None = None) -> Timed:
    """A config's U-Net via `Segmenter` on a 256x256 square (cuda: a pair), seconds/call.

    The shipped inference path; random weights (the time does not depend on them), with
    `levels`, `context_bins`, `block` and `full_res_convs` changed when given (the
    candidates and unet_endovis15.pt's bn_relu order, run BatchNorm-folded, in
    models/README.md)."""
    import dataclasses

    import torch

    from endo_drake.vision.segmentation import Segmenter
    from endo_drake.vision.unet import CONFIGS, UNet
    config = CONFIGS[config_name]
    config = dataclasses.replace(
        config, levels=config.levels if levels is None else levels,
        context_bins=config.context_bins if context_bins is None else context_bins,
        block=config.block if block is None else block,
        full_res_convs=config.full_res_convs if full_res_convs is None else full_res_convs)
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


register("segmentation_compact_256", segmentation,
         "The compact U-Net (the shipped config), seconds per 256x256 square.",
         config_name="compact")
register("segmentation_paper_256", segmentation,
         "The paper's U-Net, seconds per 256x256 square.", slow=True, config_name="paper")
register("segmentation_compact_context_256", segmentation,
         "The compact U-Net with context bins (1, 2, 4), seconds per 256x256 square.",
         config_name="compact", context_bins=(1, 2, 4))
register("segmentation_compact5_context_256", segmentation,
         "The compact U-Net at 5 levels with context bins (1, 2, 4), seconds per 256x256 "
         "square.", config_name="compact", levels=5, context_bins=(1, 2, 4))
register("segmentation_compact5_context_thin_256", segmentation,
         "The compact U-Net at 5 levels with context bins (1, 2, 4) and one convolution in "
         "each full-resolution block, seconds per 256x256 square.", config_name="compact",
         levels=5, context_bins=(1, 2, 4), full_res_convs=1)
register("segmentation_compact_bn_relu_256", segmentation,
         "The compact U-Net with Conv-BN-ReLU blocks, BatchNorm folded (unet_endovis15.pt's "
         "architecture), seconds per 256x256 square.", config_name="compact", block="bn_relu")


@stage("baseline_segmentation_paper_eager_256", compared_to="segmentation_compact_256",
       slow=True)
def segmentation_eager(ctx: BenchContext) -> Timed:
    """The paper's U-Net in plain eager PyTorch (NCHW), seconds per 256x256 square."""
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


@stage("baseline_segmentation_compact_int8_256", compared_to="segmentation_compact_256")
def segmentation_int8(ctx: BenchContext) -> Timed:
    """The compact U-Net quantized to int8, seconds per 256x256 square.

    FX graph mode, static, the x86 engine, calibrated on 8 random squares: tried for speed on
    CPU, not used (slower)."""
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
    """16 synthetic 256x256 scenes with 2 tools each (seed 0)."""
    from endo_drake.vision.synthetic import random_scene
    rng = np.random.default_rng(0)
    return [random_scene(rng, (256, 256), n_tools=2) for _ in range(16)]


def _skeletons():
    """The skeletons of `_scenes()`'s masks."""
    from endo_drake.vision.skeleton_graph import skeletonize_mask
    return [skeletonize_mask(s.mask) for s in _scenes()]


@stage("mask_to_tips_256")
def mask_to_tips(ctx: BenchContext) -> Timed:
    """`tooltips.localize` on a 256x256 synthetic 2-tool mask, seconds per mask."""
    from endo_drake.vision.tooltips import localize
    scenes, it = _scenes(), iter(range(10**9))

    def run():
        scene = scenes[next(it) % 16]
        return localize(scene.mask, scene.content)
    return run, lambda inst: _check(any(i.tips for i in inst), "no tips in a 2-tool mask")


@stage("skeleton_graph_256")
def skeleton_graph(ctx: BenchContext) -> Timed:
    """`skeleton_graph.build_graph` on a 256x256 skeleton, seconds per skeleton."""
    from endo_drake.vision.skeleton_graph import build_graph
    skeletons, it = _skeletons(), iter(range(10**9))
    return (lambda: build_graph(skeletons[next(it) % 16]),
            lambda g: _check(len(g.pos) >= 2, f"{len(g.pos)} graph nodes"))


@stage("baseline_graph_sknw_networkx", compared_to="skeleton_graph_256")
def graph_sknw(ctx: BenchContext) -> Timed:
    """`sknw.build_sknw` (networkx) on the same 256x256 skeletons, seconds per skeleton."""
    import sknw
    skeletons, it = _skeletons(), iter(range(10**9))
    return (lambda: sknw.build_sknw(skeletons[next(it) % 16].astype(np.uint16)),
            lambda g: _check(g.number_of_nodes() >= 2, "sknw graph nodes"))


def stereo(ctx: BenchContext, bounded: bool) -> Timed:
    """NCC disparities of two tips on rectified 1920x1080 views, seconds per pair of tips.

    Textured views 8 px apart; `bounded`: the search limited to the disparities of depths
    1-50 cm (the simulated endoscope at 1080p), else unbounded."""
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


register("stereo_two_tips_1080p", stereo,
         "NCC of two tips at 1920x1080, the search bounded by the depth range (1-50 cm), "
         "seconds per pair.", bounded=True)
register("baseline_stereo_unbounded_two_tips_1080p", stereo,
         "NCC of two tips at 1920x1080, the search unbounded, seconds per pair.",
         compared_to="stereo_two_tips_1080p", bounded=False)


@stage("ekf_step")
def ekf_step(ctx: BenchContext) -> Timed:
    """One tip EKF predict + update (`TipEKF`, 1920x1080 camera), seconds per step."""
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


@stage("servo_step")
def servo_step(ctx: BenchContext) -> Timed:
    """One hybrid visual-servo tip velocity (`servo.tip_velocity`), seconds per call."""
    from endo_drake.kinematics import EndoscopeModel
    from endo_drake.servo import tip_velocity
    model = EndoscopeModel()
    q, s, s_star = np.array([0.1, 0.05, 0.1]), np.array([0.03, 0.01, 0.07]), [0, 0, 0.08]
    return (lambda: tip_velocity("hybrid", s, s_star, q, model, 1.0),
            lambda v: _check(bool(np.all(np.isfinite(np.asarray(v[0] if isinstance(
                v, tuple) else v, float)))), "servo velocity"))


def fixture_damping(ctx: BenchContext, two_step: bool) -> Timed:
    """The holder's 6x6 task-space inertia and critical damping, seconds per call.

    `two_step`: `task_inertia` then `critical_damping` (pinv, Cholesky), else
    `damped_task_inertia` in one."""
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


register("fixture_damping", fixture_damping,
         "The holder controller's 6x6 inertia and damping in one (`damped_task_inertia`), "
         "seconds per call.", two_step=False)
register("baseline_fixture_damping_pinv_cholesky", fixture_damping,
         "The holder controller's 6x6 inertia, then damping (`task_inertia` + "
         "`critical_damping`: pinv, Cholesky), seconds per call.",
         compared_to="fixture_damping", two_step=True)


def frame_to_measurement(ctx: BenchContext, complete_masks: bool | None = None) -> Timed:
    """A rendered 1920x540 grab -> the tips' 3D positions (FrameToMeasurement, with the
    default scenario's shaft-width check and mask completion), s/frame. `complete_masks`:
    False leaves the completion out (None: the default scenario's `camera.complete_masks`)."""
    from endo_drake.scenario import load_scenario
    from endo_drake.vision.frame_to_measurement import FrameToMeasurement, StereoIntrinsics
    from endo_drake.vision.preprocess import InterleavedRectifier
    from endo_drake.vision.segmentation import Segmenter
    cam = _Camera(ctx.frame_dir)
    camera = load_scenario("default").camera
    f2m = FrameToMeasurement(Segmenter.load(device=ctx.device), cam.content,
                             StereoIntrinsics(*cam.intrinsics),
                             InterleavedRectifier(cam.calibration, (1920, 1080), 270),
                             shaft_diameter_m=camera.shaft_diameter_m,
                             complete_masks=(camera.complete_masks if complete_masks is None
                                             else complete_masks))
    return lambda: f2m.interleaved(cam.grab), _check_tips


register("frame_to_measurement", frame_to_measurement,
         "A rendered 1920x540 grab -> the tips' 3D positions (FrameToMeasurement, with the "
         "default scenario's shaft-width check and mask completion), s/frame.")
register("frame_to_measurement_without_completion", frame_to_measurement,
         "`frame_to_measurement` without the mask completion (`camera.complete_masks: "
         "false`), s/frame.", compared_to="frame_to_measurement", complete_masks=False)


@stage("baseline_frame_to_measurement_full_frames", compared_to="frame_to_measurement",
       slow=True)
def frame_to_measurement_full(ctx: BenchContext) -> Timed:
    """A rendered grab -> 3D tips via full 1920x1080 images, seconds per frame.

    Split + upsample + rectify both views, segment the left (its content disc searched),
    resize the mask back, localize on the full mask (`pipeline.localize_frame`)."""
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


def track_720x576(ctx: BenchContext, input_size: int | None = None) -> Timed:
    """`endo-drake track` on a 720x576 MJPG video, no overlays, seconds per frame.

    Decode the next frame (an MJPG video of the rendered frame's left view), then
    `vision.track.Tracker.step` (segmentation area, U-Net at 256, localization at 256, tip
    EKF); with `input_size`, the shipped weights run at that size (U-Net and localization),
    as a file trained at it (`train --input-size`) does."""
    import dataclasses

    from endo_drake.vision import track
    from endo_drake.vision.segmentation import Segmenter
    from endo_drake.vision.unet import UNet
    cam = _Camera(ctx.frame_dir)
    view = cv2.resize(cam.grab[0::2], (1920, 1080), interpolation=cv2.INTER_LINEAR)
    left = cv2.resize(view[:, 285:1635], (720, 576), interpolation=cv2.INTER_AREA)  # 5:4
    video = Path(tempfile.mkdtemp(prefix="endo_drake_bench_")) / "track.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, (720, 576))
    for k in range(16):
        writer.write(np.roll(left, k, axis=1))
    writer.release()
    segmenter = Segmenter.load(device=ctx.device)
    if input_size is not None:  # the same weights at another size (they do not depend on it)
        model = UNet(dataclasses.replace(segmenter.model.config, input_size=input_size))
        model.load_state_dict(segmenter.model.state_dict())
        segmenter = Segmenter(model, device=ctx.device)
    tracker = track.Tracker(segmenter, fps=25.0)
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


register("track_720x576", track_720x576)
register("track_720x576_at_320", track_720x576,
         "`endo-drake track` on a 720x576 MJPG video, no overlays, the U-Net and the "
         "localization at 320 (a file trained with --input-size 320), seconds per frame.",
         input_size=320)


def closed_loop(ctx: BenchContext, oracle: str | None, plant: str, duration: float,
                quick_duration: float) -> Timed:
    """`simulate` of the default scenario, wall seconds per simulated second.

    Run once for `duration` s (`quick_duration` with --quick), timed over its 0.5 s chunks
    (`per_sim_second`); vision, with its replay and plots, when `oracle` is None."""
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


register("closed_loop_vision", closed_loop,
         "The closed loop with vision on the arm, 60 s (2 s quick), wall s per simulated s.",
         per_sim_second=True, oracle=None, plant="arm", duration=60.0, quick_duration=2.0)
register("closed_loop_oracle_arm", closed_loop,
         "The closed loop with the 3D oracle on the arm, 20 s (2 s quick), wall s per "
         "simulated s.", per_sim_second=True, oracle="oracle-3d", plant="arm", duration=20.0,
         quick_duration=2.0)
register("closed_loop_oracle_ideal", closed_loop,
         "The closed loop with the 3D oracle on the ideal plant, 60 s (5 s quick), wall s per "
         "simulated s.", per_sim_second=True, oracle="oracle-3d", plant="ideal",
         duration=60.0, quick_duration=5.0)


def lcm_link(ctx: BenchContext, kind: str) -> Timed:
    """One `kind` message over the robot link in-process (memq://), seconds per message.

    Encode, publish, handle, decode and check: the wall time the LCM path adds."""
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


register("lcm_status_message", lcm_link,
         "One robot status message over LCM in-process, seconds per message.", kind="status")
register("lcm_command_message", lcm_link,
         "One robot command message over LCM in-process, seconds per message.",
         kind="command")
register("lcm_stereo_images_480x270", lcm_link,
         "One raw 480x270 RGBA stereo pair over LCM in-process, seconds per message.",
         kind="images")

#: baseline stage -> the shipped stage it is compared to (from the registrations)
BASELINES = {s.name: s.compared_to for s in registered() if s.compared_to is not None}


# -- running -----------------------------------------------------------------------------------


def _repeats(name: str, repeats: int) -> int:
    return max(3, repeats // 10) if _REGISTRY[name].slow else repeats


def _run_stage(name: str, repeats: int, frame_dir: str, quick: bool, device: str,
               queue) -> None:
    """In the stage's own process: build, time, check; put (name, result or error)."""
    try:
        bench_stage = _REGISTRY[name]
        ctx = BenchContext(Path(frame_dir), quick, device)
        run, check = bench_stage.setup(ctx)
        if bench_stage.per_sim_second:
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
