"""Synthetic segmentation data from the simulated station: `endo-drake dataset`.

Each frame: a random endoscope pose (arm by inverse kinematics), 0, 1 or 2 graspers in view
(about 40 % of frames without tools, as the paper's data) with their jaw tips anywhere over
the image's disc, the rim included, random jaw openings; or, in 25 % of the frames (task
poses), both graspers where the closed loop's scene has them (the simulated surgeon's LASTT
plan at a random time, or the station's hold poses) and the scope tilted up to 0.55 rad, so
that the task's own tool views, in zone C and at the rim, are in the data; rendered left
images and tool masks from the label image. Randomized: the light on the scope (intensity,
cone, attenuation) and the shafts' colour (black plastic, or in half the chunks light grey
steel, shaded by the renderer) per chunk of frames; a quarter of the drawn tools close to the
scope (jaw tips 1.8-4 cm away); in the image (all but 15 % of the frames, which stay
as the station renders them): the background (the trainer with a tissue hue, or in half the
frames a procedural tissue texture with fat-like bright regions and glints, lit by the
render's smoothed light), the instrument material (as rendered, black plastic, dull metal,
grey to bright steel), the tools tinted by the background's colour balance (reflections, half
the frames), polished steel jaws with a specular streak (60 % of the frames with jaws),
brightness, contrast, gamma, colour balance, specular glints, blur, noise, smoke-like haze
and small occlusions (the mask loses the occluded tool pixels). The station's optics
(content disc, vignetting) are applied as in the station. In DEFOCUS_SHARE of the frames the
render gets a fixed-focus scope's depth of field (`defocus`): what is nearer than 5 cm is
blurred the more the nearer it is, as real tools close to the lens are.
Deterministic for a seed: frame i draws from default_rng([seed, i]) (whether it has task poses
from default_rng([seed, i, 1]), its defocus from default_rng([seed, i, 2])) and its chunk's
light from default_rng([seed, 10**6 + chunk]).
"""

from __future__ import annotations

import json
import multiprocessing
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from endo_drake.kinematics import EndoscopeModel
from endo_drake.scenario import Scenario, StationConfig, load_scenario, scenario_to_yaml

__all__ = ["augment", "defocus", "generate", "render_frame", "tissue_texture"]

CHUNK = 25
RAW_SHARE = 0.15  # frames left as the station renders them (no image-space randomization)
TASK_SHARE = 0.25  # frames with the tools where the closed loop's scene has them (task poses)
STEEL_SHAFT_SHARE = 0.5  # chunks rendered with light grey (steel) shafts instead of black
NEAR_SHARE = 0.25  # tools with their jaw tips 1.8-4 cm from the lens (large in the view)
DEFOCUS_SHARE = 0.3  # frames rendered with the depth of field of a scope focused beyond 5 cm
FOCUS_NEAR_M = 0.05  # sharp from here on
_BLACK_SHAFT_RGB = tuple(StationConfig().grasper_shaft_rgb)  # the scene's own black plastic


def _station(scenario: Scenario, light_rng: np.random.Generator,
             steel_share: float = STEEL_SHAFT_SHARE):
    """A station without surgeon, with the chunk's random light and shafts (_draw_chunk_look)."""
    from endo_drake.stations.sim import MakeSimStation

    _draw_chunk_look(scenario.station, light_rng, steel_share)
    return MakeSimStation(scenario)


def _draw_chunk_look(st, light_rng: np.random.Generator,
                     steel_share: float = STEEL_SHAFT_SHARE) -> None:
    """Set a chunk's random light on the scope (intensity, cone, attenuation) and the graspers'
    shaft colour (black, or in steel_share of the chunks light grey steel) in a
    StationConfig."""
    st.light_intensity = float(light_rng.uniform(0.9, 2.4))
    st.light_cone_deg = float(light_rng.uniform(55.0, 85.0))
    st.light_attenuation_quadratic = float(light_rng.uniform(4.0, 20.0))
    if light_rng.random() < steel_share:  # steel instruments, shaded as rendered
        grey = float(light_rng.uniform(0.25, 0.8))
        st.grasper_shaft_rgb = [grey * float(light_rng.uniform(0.93, 1.0)),
                                grey * float(light_rng.uniform(0.96, 1.0)), grey]
    else:
        st.grasper_shaft_rgb = list(_BLACK_SHAFT_RGB)


def render_frame(station, context, rng: np.random.Generator, model: EndoscopeModel,
                 scenario: Scenario, task_pose: bool = False,
                 near_share: float = NEAR_SHARE, blur_px: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pose the scene at random, render the left camera: (BGR image, tool mask: 0 background,
    1 shaft, 2 jaws). task_pose: both tools where the closed loop's scene has them (the
    simulated surgeon's LASTT plan at a random time, or the station's hold poses) and the scope
    tilted up to 0.55 rad, so that the tools also lie in zone C and at the rim; otherwise the jaw
    tips are drawn over the view (_tip_in_view; near_share of them close to the lens).
    blur_px > 0: with the depth of field of `defocus` (sigma per unit of nearness, pixels)."""
    from endo_drake.stations.grasper import grasper_q

    plant = station.GetSubsystemByName("plant")
    pc = plant.GetMyContextFromRoot(context)
    arm = plant.GetModelInstanceByName("virtuose6d")
    if task_pose:  # tilted up to 0.55 rad in any direction, uniform over that disc
        tilt, direction = 0.55 * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        pitch_yaw = tilt * np.array([np.cos(direction), np.sin(direction)])
    else:
        pitch_yaw = rng.uniform(-0.3, 0.3, 2)
    q_scope = np.array([*pitch_yaw, rng.uniform(0.05, 0.11), rng.uniform(-0.3, 0.3)])
    q_arm = _arm_for(plant, q_scope, model, scenario)
    if q_arm is not None:
        plant.SetPositions(pc, arm, q_arm)
    if task_pose:
        for side, q in _task_grasper_q(plant, pc, rng, scenario).items():
            plant.SetPositions(pc, plant.GetModelInstanceByName(f"{side}_grasper"), q)
        return _render(station, context, plant, blur_px)
    camera = plant.GetFrameByName("camera")
    half_fov = np.tan(np.deg2rad(scenario.endoscope.field_of_view_deg) / 2.0)
    n_tools = int(rng.choice([0, 1, 2], p=[0.4, 0.3, 0.3]))
    sides = ["left", "right"]
    rng.shuffle(sides)
    for side in ("left", "right"):
        g = plant.GetModelInstanceByName(f"{side}_grasper")
        if side in sides[:n_tools]:
            X_GC = plant.CalcRelativeTransform(pc, plant.GetFrameByName("trocar", g), camera)
            s = _tip_in_view(rng, half_fov, near_share)
            try:
                q = grasper_q(X_GC @ s, opening=rng.uniform(0.0, 0.9), roll=rng.uniform(-1, 1))
            except ValueError:
                q = np.array([0.0, 0.0, 0.011, 0.0, 0.0, 0.0])
        else:
            q = np.array([0.0, 0.0, 0.011, 0.0, 0.0, 0.0])  # pulled back to its trocar
        plant.SetPositions(pc, g, np.clip(q, [-1.2, -1.2, 0.011, -3.1, 0, 0],
                                          [1.2, 1.2, 0.3, 3.1, 0.8, 0.8]))
    return _render(station, context, plant, blur_px)


def _task_grasper_q(plant, pc, rng: np.random.Generator, scenario: Scenario
                    ) -> dict[str, np.ndarray]:
    """Both graspers' joints as in the closed loop's scene: in half the frames the station's
    hold poses (the scene without surgeon), else the simulated surgeon's LASTT plan (a random
    seed) at a random time of one pass."""
    from endo_drake.stations.sim import surgeon_plan
    from endo_drake.stations.surgeon import plan_grasper_q

    if rng.random() < 0.5:
        return {side: np.asarray(getattr(scenario.station, f"{side}_grasper_q"), float)
                for side in ("left", "right")}
    plan = surgeon_plan(scenario, seed=int(rng.integers(0, 2**31)))
    t = np.array([rng.uniform(0.0, plan.duration)])
    q = {}
    for side in ("left", "right"):
        trocar = plant.GetFrameByName("trocar", plant.GetModelInstanceByName(f"{side}_grasper"))
        X_GW = plant.CalcRelativeTransform(pc, trocar, plant.world_frame())
        q[side] = plan_grasper_q(plan, side, X_GW, t)[0]
    return q


def _render(station, context, plant, blur_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The left camera's BGR image through the station's optics and its tool mask (0, 1 shaft,
    2 jaws), inside the optics' disc; blur_px > 0: the render through `defocus` (by its depth
    image) before the optics."""
    from endo_drake.stations.sim import tool_labels

    cam = station.GetSubsystemByName("left_camera")
    sensor = cam.sensor()  # the continuous sensor inside the discrete one: renders on Eval
    sensor_ctx = cam.GetSubsystemContext(sensor, cam.GetMyContextFromRoot(context))
    color = sensor.color_image_output_port().Eval(sensor_ctx).data[..., :3]
    label = sensor.label_image_output_port().Eval(sensor_ctx).data[..., 0]
    optics = station.GetSubsystemByName("left_optics")  # the station's disc and vignetting
    mask = (np.isin(label, tool_labels(plant)) & optics.inside).astype(np.uint8)
    mask[(mask > 0) & np.isin(label, tool_labels(plant, "jaw"))] = 2
    if blur_px > 0:
        depth = sensor.depth_image_32F_output_port().Eval(sensor_ctx).data[..., 0].copy()
        depth[~np.isfinite(depth) | (depth <= 0)] = np.inf  # out of range: far
        color = defocus(np.ascontiguousarray(color), depth, blur_px)
    image = optics.shade(color)
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR), mask


def defocus(image: np.ndarray, depth: np.ndarray, blur_px: float,
            focus_near_m: float = FOCUS_NEAR_M) -> np.ndarray:
    """A fixed-focus scope's depth of field on an (H, W, C) uint8 image: each pixel blurred
    with a Gaussian of sigma blur_px * (focus_near_m / depth - 1) pixels where nearer than
    focus_near_m (sharp beyond; at most 4 blur_px), interpolated between a few blurred copies
    of the image. depth: metres, the image's size (inf: far)."""
    if depth.shape != image.shape[:2]:
        raise ValueError(f"depth {depth.shape} and image {image.shape[:2]} differ")
    sigma = blur_px * np.clip(focus_near_m / np.maximum(depth, 1e-6) - 1.0, 0.0, 4.0)
    levels = [0.0, 0.5, 1.0, 2.0, 4.0]
    copies = np.stack([image.astype(np.float32)] + [
        cv2.GaussianBlur(image, (0, 0), blur_px * lv).astype(np.float32) for lv in levels[1:]])
    scale = np.asarray(levels) * blur_px
    k = np.clip(np.searchsorted(scale, sigma, side="right") - 1, 0, len(levels) - 2)
    t = np.clip((sigma - scale[k]) / (scale[k + 1] - scale[k]), 0.0, 1.0)[..., None]
    rows, cols = np.indices(k.shape)  # each pixel between its two bracketing copies
    out = (1.0 - t) * copies[k, rows, cols] + t * copies[k + 1, rows, cols]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _tip_in_view(rng: np.random.Generator, half_fov: float,
                 near_share: float = NEAR_SHARE) -> np.ndarray:
    """A jaw tip position (m, camera frame {C}: z along the view) anywhere over the image's
    disc, denser at the centre: the off-axis radius is u ** 1.5 of the disc's (u uniform), so
    29 % of the tips lie in zone C, out to the rim where a tool enters the view; depth 3 to
    11 cm, or 1.8 to 4 cm in near_share of the tools (close to the scope, large in the view,
    as real instruments often are). half_fov: tan of half the field of view."""
    r = rng.uniform() ** 1.5 * half_fov  # tan of the angle off the axis
    angle = rng.uniform(-np.pi, np.pi)
    near = rng.random() < near_share
    depth = rng.uniform(0.018, 0.04) if near else rng.uniform(0.03, 0.11)
    return depth * np.array([r * np.cos(angle), r * np.sin(angle), 1.0])


_IK_CACHE: dict = {}  # the last arm solution of this process: a good guess for the next


def _arm_for(plant, q_scope, model, scenario):
    """Arm joints for an endoscope configuration, or None when out of reach (the arm then
    keeps its pose)."""
    from pydrake.math import RigidTransform

    from endo_drake.stations.sim import incision_frame, solve_arm
    tip = plant.GetFrameByName("tip")
    arm = plant.GetModelInstanceByName("virtuose6d")
    X_WT = incision_frame(scenario) @ RigidTransform(model.tip_pose(q_scope))
    guess = _IK_CACHE.get("last", np.asarray(scenario.station.arm_ik_guess, float))
    try:
        q = solve_arm(plant, arm, tip, X_WT, guess)
    except RuntimeError:
        return None
    _IK_CACHE["last"] = q
    return q


def augment(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator,
            raw_share: float = RAW_SHARE) -> tuple[np.ndarray, np.ndarray]:
    """Image-space domain randomization (module docstring) of a BGR image and its tool mask
    (> 0 tool; 2 marks the jaws, which may get their own polished metal); returns (image, 0/1
    mask)."""
    img = image.astype(np.float32) / 255.0
    inside = img.max(axis=2) > 0.01
    h, w = mask.shape
    jaws = mask == 2
    m = (mask > 0).astype(np.uint8)
    if rng.random() < raw_share:  # the station's own look, as the closed loop sees it
        return image.copy(), m
    tool = m > 0
    if rng.random() < 0.5:  # tissue instead of the trainer, lit as the render is
        # the light's fall-off, smoothed: tissue close to the scope is lit more evenly
        shading = cv2.GaussianBlur(img.max(axis=2), (0, 0), w / 10.0)
        shading /= max(float(np.percentile(shading[inside], 98)), 0.05)
        shading = rng.uniform(0.3, 0.6) + 0.6 * np.clip(shading, 0.0, 1.0)
        tissue = tissue_texture((h, w), rng) * shading[..., None]
        img[~tool] = tissue[~tool]
    else:  # the trainer: tint the non-tool pixels towards reds and pinks (BGR)
        tint = np.array([rng.uniform(0.7, 1.1), rng.uniform(0.7, 1.1), rng.uniform(0.9, 1.3)])
        img[~tool] *= tint
    # Instrument material: as rendered (black shaft, metal jaws), black plastic, dull metal,
    # grey to bright steel (real shafts close to the scope are often light grey).
    if tool.any():
        kind = rng.random()
        if kind < 0.2:
            img[tool] *= rng.uniform(0.12, 0.35)  # black plastic
        elif kind < 0.4:
            img[tool] = img[tool] * rng.uniform(0.45, 0.8) + rng.uniform(-0.05, 0.05, 3)
        elif kind < 0.75:  # steel shafts, slightly blue
            img[tool] = _steel(img[tool], rng, (0.3, 0.9), 0.5, ([0.95, 0.9, 0.85],
                                                                 [1.15, 1.05, 1.0]))
    # Metal reflects the scene: in half the frames the tools take on the background's colour
    # balance (real light shafts in the abdomen look reddish grey).
    if tool.any() and (~tool & inside).any() and rng.random() < 0.5:
        background = img[~tool & inside].mean(axis=0)
        balance = background / max(float(background.mean()), 1e-3)
        k = rng.uniform(0.2, 0.7)
        img[tool] *= (1.0 - k) + k * balance
    # Polished steel jaws, as on real graspers behind a dark shaft: bright, tinted by the
    # tissue they reflect, a specular streak along them.
    if jaws.any() and rng.random() < 0.6:
        img[jaws] = _steel(img[jaws], rng, (0.5, 0.9), 0.8, ([0.8, 0.8, 0.95], [1.0, 1.0, 1.15]))
        ys, xs = np.nonzero(jaws)
        streak = np.zeros((h, w), np.uint8)
        i, j = rng.integers(0, len(ys), 2)
        cv2.line(streak, (int(xs[i]), int(ys[i])), (int(xs[j]), int(ys[j])), 1,
                 int(rng.integers(1, 3)))
        img[(streak > 0) & jaws] = 1.0
    # Specular glints on the tools and the tissue.
    for _ in range(int(rng.integers(0, 6))):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        axes = (int(rng.integers(1, max(2, w // 40))), int(rng.integers(1, max(2, h // 60))))
        cv2.ellipse(img, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360,
                    (1.0, 1.0, 1.0), -1)
    # Small occlusions (tissue blobs over parts of the tools).
    for _ in range(int(rng.integers(0, 3))):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.integers(2, max(3, w // 25)))
        colour = tuple(float(c) for c in rng.uniform([0.1, 0.1, 0.35], [0.3, 0.3, 0.7]))
        cv2.circle(img, (cx, cy), r, colour, -1)
        cv2.circle(m, (cx, cy), r, 0, -1)
    # Global photometry.
    img = img * rng.uniform(0.6, 1.4) + rng.uniform(-0.08, 0.08)
    img = np.clip(img, 0, 1) ** rng.uniform(0.7, 1.4)
    img *= rng.uniform(0.85, 1.15, 3)
    # Haze, blur, noise.
    if rng.random() < 0.4:
        a = rng.uniform(0.05, 0.35)
        img = (1 - a) * img + a * rng.uniform(0.6, 0.9)
    if rng.random() < 0.5:
        k = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (k, k), 0)
    img += rng.normal(0, rng.uniform(0.0, 0.04), img.shape).astype(np.float32)
    img[~inside] = 0.0  # keep the black surround
    m[~inside] = 0
    return (np.clip(img, 0, 1) * 255).astype(np.uint8), m


def _steel(pixels: np.ndarray, rng: np.random.Generator, level: tuple[float, float],
           contrast: float, tint: tuple[list[float], list[float]]) -> np.ndarray:
    """(n, 3) BGR pixels in [0, 1] as steel: a random grey level (in `level`) with the
    render's shading on it (its luminance's deviation times `contrast`), a random BGR tint
    (between tint's bounds)."""
    lum = pixels.mean(axis=1, keepdims=True)
    grey = rng.uniform(*level) + contrast * (lum - lum.mean())
    return grey * rng.uniform(*tint)


def tissue_texture(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A random tissue-like BGR float image in [0, 1]: smooth multi-scale noise between a
    dark red (liver, muscle) and a pink, bright yellow-white blobs (fat, gallbladder) and
    small specular glints."""
    h, w = size

    def noise(cells: int) -> np.ndarray:
        small = rng.random((cells, max(2, cells * w // h))).astype(np.float32)
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)

    n = 0.6 * noise(int(rng.integers(3, 7))) + 0.4 * noise(int(rng.integers(10, 30)))
    dark = rng.uniform([0.05, 0.05, 0.25], [0.2, 0.2, 0.55])  # BGR
    pink = rng.uniform([0.35, 0.35, 0.6], [0.65, 0.6, 0.95])
    t = np.clip((n - n.min()) / max(float(np.ptp(n)), 1e-6), 0, 1)[..., None]
    img = dark + (pink - dark) * t ** rng.uniform(0.7, 2.0)
    if rng.random() < 0.6:  # fat / gallbladder: bright yellowish regions
        fat = noise(int(rng.integers(2, 5)))
        blob = np.clip((fat - rng.uniform(0.55, 0.8)) * 8.0, 0, 1)[..., None]
        colour = rng.uniform([0.55, 0.75, 0.8], [0.85, 0.95, 1.0])
        img = img * (1 - blob) + colour * blob * (0.85 + 0.15 * noise(40)[..., None])
    glints = (noise(int(rng.integers(30, 70))) > rng.uniform(0.975, 0.995)).astype(np.uint8)
    img[glints > 0] = 1.0
    return img.astype(np.float32)


def _chunk(args) -> list[tuple[str, int]]:
    (seed, chunk, first, count, out, scenario_yaml, raw_share, task_share, steel_share,
     near_share, defocus_share) = args
    from pydrake.common.yaml import yaml_load_typed

    scenario = yaml_load_typed(schema=Scenario, data=scenario_yaml)
    _IK_CACHE.clear()  # a chunk's frames must not depend on which process ran before
    station = _station(scenario, np.random.default_rng([seed, 10**6 + chunk]), steel_share)
    context = station.CreateDefaultContext()
    model = scenario.endoscope.model()
    written = []
    for i in range(first, first + count):
        rng = np.random.default_rng([seed, i])
        task_pose = bool(np.random.default_rng([seed, i, 1]).random() < task_share)
        focus_rng = np.random.default_rng([seed, i, 2])
        blur_px = (float(focus_rng.uniform(0.6, 2.0)) * scenario.camera.width_px
                   * scenario.station.render_scale / 480.0
                   if focus_rng.random() < defocus_share else 0.0)
        image, mask = render_frame(station, context, rng, model, scenario, task_pose,
                                   near_share, blur_px)
        image, mask = augment(image, mask, rng, raw_share)
        name = f"{i:06d}"
        cv2.imwrite(str(out / "images" / f"{name}.png"), image)
        cv2.imwrite(str(out / "masks" / f"{name}.png"), mask * 255)
        written.append((name, int(mask.any())))
    return written


def generate(out_dir: str | Path, frames: int, seed: int = 0, workers: int = 1,
             scenario: Scenario | None = None, progress: bool = True,
             raw_share: float = RAW_SHARE, task_share: float = TASK_SHARE,
             steel_share: float = STEEL_SHAFT_SHARE, near_share: float = NEAR_SHARE,
             defocus_share: float = DEFOCUS_SHARE) -> dict:
    """Render `frames` frames into out_dir/images and out_dir/masks; write manifest.json.
    raw_share: the fraction of frames left as the station renders them (1.0: a set of the
    closed loop's own look, e.g. to validate on). task_share: the fraction of frames with the
    tools where the closed loop's scene has them (render_frame's task_pose). steel_share: the
    fraction of chunks of 25 frames with light grey steel shafts (else black plastic);
    near_share: the fraction of the randomly posed tools with their jaw tips 1.8-4 cm from
    the lens (e.g. higher to fine-tune on large tools); defocus_share: the fraction of frames
    with the depth of field of a scope focused beyond 5 cm (`defocus`, 0.6-2 px of sigma per
    unit of nearness at 480 px wide)."""
    for name, share in (("raw_share", raw_share), ("task_share", task_share),
                        ("steel_share", steel_share), ("near_share", near_share),
                        ("defocus_share", defocus_share)):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {share}")
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    base = scenario or load_scenario("default")
    overrides = {"surgeon.enabled": False, "station.render_cameras": True}
    scen = load_scenario("default", overrides=overrides) if scenario is None else base
    scen.surgeon.enabled = False
    text = scenario_to_yaml(scen)
    jobs = [(seed, c, c * CHUNK, min(CHUNK, frames - c * CHUNK), out, text, raw_share,
             task_share, steel_share, near_share, defocus_share)
            for c in range((frames + CHUNK - 1) // CHUNK)]
    t0, done, results = time.perf_counter(), 0, []
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(max(1, workers)) as pool:
        for chunk in pool.imap(_chunk, jobs):
            results += chunk
            done += len(chunk)
            if progress:
                bar = int(30 * done / frames)
                print(f"\rdataset [{'#' * bar}{'-' * (30 - bar)}] {done}/{frames} "
                      f"({time.perf_counter() - t0:.0f} s)", end="", file=sys.stderr,
                      flush=True)
    if progress:
        print(file=sys.stderr)
    manifest = {"seed": seed, "frames": frames, "raw_share": raw_share,
                "task_share": task_share, "steel_shaft_share": steel_share,
                "near_share": near_share, "defocus_share": defocus_share,
                "with_tools": sum(t for _, t in results),
                "without_tools": sum(1 - t for _, t in results), "scenario": text,
                "generator": "endo_drake.stations.dataset"}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest
