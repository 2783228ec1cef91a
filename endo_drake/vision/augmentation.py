"""Online augmentation of training batches (`endo-drake train --augment`): every epoch sees
each frame differently, on top of the randomization baked into a data set.

Geometric: a rotation of the square about its centre (the content disc's centre: the disc
stays where it is, tools enter from every side) and, in some frames, a zoom towards a random
point (tools closer to the scope, larger than the renders make them). Photometric: brightness,
contrast, gamma, saturation (grey in some frames), a small hue rotation. The black surround
stays black. Distractors (`endo-drake train --distractors SHARE`, `add_distractors`): bright
tissue painted over the background of some frames, what a segmenter trained on renders takes
for tools in real video (white fat, fascia, glare). Tool recolouring (`endo-drake train
--tool-recolour SHARE`, `recolour_tools`): the tool's pixels, or the part of them within a
random disc (jaws of another material than the shaft), darkened or brightened and tinted, so
that a model trained on silver jaws also takes black ones for tool. Surfaces (`endo-drake
train --surfaces SHARE`, `repaint_surfaces`): the whole background of some frames painted
anew, its own structure in random colours or a fresh random surface (one or two tones,
textured) under the render's light fall-off, in some the tools' soft shadow on it, so that
a model trained on one scene's walls does not take "dark on that wall" for "tool". Pure torch;
images (N, 3, S, S) RGB float in [0, 1], masks (N, S, S).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["Augmentation", "Distractors", "Surfaces", "ToolRecolour", "add_distractors",
           "augment_batch", "recolour_tools", "repaint_surfaces"]


def _check_batch(images: torch.Tensor, masks: torch.Tensor) -> None:
    """Raise ValueError unless images are (N, 3, S, S) and masks (N, S, S)."""
    if images.ndim != 4 or images.shape[1] != 3 or masks.shape != (images.shape[0],
                                                                    *images.shape[2:]):
        raise ValueError(f"images must be (N, 3, S, S) and masks (N, S, S); got "
                         f"{tuple(images.shape)} and {tuple(masks.shape)}")


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """Ranges of the online augmentation. Angles in radians; zoom: the side of the view
    divided by the side of the zoomed view (1: none)."""

    max_rotation: float = np.pi
    zoom_share: float = 0.3
    max_zoom: float = 1.6
    brightness: tuple[float, float] = (0.75, 1.3)
    contrast: tuple[float, float] = (0.7, 1.3)
    gamma: tuple[float, float] = (0.75, 1.35)
    saturation: tuple[float, float] = (0.4, 1.4)
    grey_share: float = 0.1
    max_hue: float = 0.25

    def __post_init__(self) -> None:
        if not 0.0 <= self.zoom_share <= 1.0:
            raise ValueError(f"zoom_share must be a share in [0, 1], got {self.zoom_share}")
        if not (np.isfinite(self.max_zoom) and self.max_zoom >= 1.0):
            raise ValueError(f"max_zoom must be >= 1 (1: no zoom), got {self.max_zoom}")
        if not (np.isfinite(self.max_rotation) and self.max_rotation >= 0.0):
            raise ValueError(f"max_rotation must be >= 0 rad, got {self.max_rotation}")

    def geometric_only(self) -> Augmentation:
        """The same rotation and zoom without the photometry (every photometric range
        neutral: the random draws, hence the geometry of a seed, stay the same)."""
        return dataclasses.replace(self, brightness=(1.0, 1.0), contrast=(1.0, 1.0),
                                   gamma=(1.0, 1.0), saturation=(1.0, 1.0), grey_share=0.0,
                                   max_hue=0.0)


def augment_batch(images: torch.Tensor, masks: torch.Tensor, rng: np.random.Generator,
                  aug: Augmentation | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A randomly transformed copy of a batch: (images (N, 3, S, S) float in [0, 1], masks
    (N, S, S) of the masks' dtype). Draws from rng only (deterministic for its state)."""
    a = aug or Augmentation()
    _check_batch(images, masks)
    n = images.shape[0]
    x = images.float()
    inside = (x.amax(dim=1, keepdim=True) > 0.01).float()  # the content disc
    # Geometric: output pixel p samples the input at R(angle) p / zoom + shift (normalized
    # coordinates, the square's centre at 0).
    angle = rng.uniform(-a.max_rotation, a.max_rotation, n)
    zoom = np.where(rng.random(n) < a.zoom_share, rng.uniform(1.0, a.max_zoom, n), 1.0)
    shift = (1.0 - 1.0 / zoom)[:, None] * rng.uniform(-1.0, 1.0, (n, 2))
    c, s = np.cos(angle) / zoom, np.sin(angle) / zoom
    theta = torch.from_numpy(np.stack([np.stack([c, -s, shift[:, 0]], 1),
                                       np.stack([s, c, shift[:, 1]], 1)], 1)).float()
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    inside = F.grid_sample(inside, grid, mode="nearest", padding_mode="zeros",
                           align_corners=False)
    y = F.grid_sample(masks[:, None].float(), grid, mode="nearest", padding_mode="zeros",
                      align_corners=False)[:, 0]
    # Photometric, per image.
    def per_image(lo_hi: tuple[float, float]) -> torch.Tensor:
        return torch.from_numpy(rng.uniform(*lo_hi, n)).float().view(n, 1, 1, 1)

    lum_w = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    x = x * per_image(a.brightness)
    mean = (x * inside).sum(dim=(1, 2, 3), keepdim=True) / (
        3 * inside.sum(dim=(1, 2, 3), keepdim=True)).clamp(min=1.0)
    x = (x - mean) * per_image(a.contrast) + mean
    x = x.clamp(0.0, 1.0) ** per_image(a.gamma)
    sat = per_image(a.saturation)
    sat[torch.from_numpy(rng.random(n) < a.grey_share)] = 0.0
    lum = (x * lum_w).sum(dim=1, keepdim=True)
    x = lum + (x - lum) * sat
    x = torch.einsum("nij,njhw->nihw", _hue_rotations(rng.uniform(-a.max_hue, a.max_hue, n)),
                     x)
    x = x.clamp(0.0, 1.0) * inside
    return x.contiguous(), y.to(masks.dtype)


def _hue_rotations(angles: np.ndarray) -> torch.Tensor:
    """(N, 3, 3) RGB matrices rotating colours about the grey axis by the angles (rad)."""
    k = np.ones(3) / np.sqrt(3.0)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    out = [np.cos(t) * np.eye(3) + np.sin(t) * cross + (1 - np.cos(t)) * np.outer(k, k)
           for t in angles]
    return torch.from_numpy(np.array(out)).float()


@dataclasses.dataclass(frozen=True)
class Distractors:
    """Bright, pale tissue over the background: `share` of the frames get 1..max_count
    patches, each a blob (fat) or, with `streak_share`, a band (fascia, a glare along a
    fold): whitish to yellowish, textured, blended at `opacity`. Sizes are fractions of the
    square's side S (scale-free); a blob covers `blob_area` of the square."""

    share: float = 0.5
    max_count: int = 3
    streak_share: float = 0.3
    blob_area: tuple[float, float] = (0.02, 0.15)
    streak_width: tuple[float, float] = (0.05, 0.14)
    streak_length: tuple[float, float] = (0.3, 0.9)
    opacity: tuple[float, float] = (0.55, 1.0)
    value: tuple[float, float] = (0.7, 1.0)


def _smooth_noise(rng: np.random.Generator, cells: int, size: int,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """(size, size) smooth noise, about [0, 1], bicubic from a cells x cells grid."""
    grid = torch.from_numpy(rng.random((1, 1, cells, cells))).float().to(device)
    return F.interpolate(grid, size=(size, size), mode="bicubic", align_corners=False)[0, 0]


def _distractor_alpha(rng: np.random.Generator, d: Distractors, size: int,
                      device: torch.device | str = "cpu") -> torch.Tensor:
    """(size, size) opacity in [0, 1] of one blob or band."""
    if rng.random() < d.streak_share:
        axis = torch.arange(size, dtype=torch.float32, device=device)
        yy, xx = torch.meshgrid(axis, axis, indexing="ij")
        cx, cy = rng.uniform(0.15, 0.85, 2) * size
        t = rng.uniform(0.0, np.pi)
        along = (xx - cx) * np.cos(t) + (yy - cy) * np.sin(t)
        across = -(xx - cx) * np.sin(t) + (yy - cy) * np.cos(t)
        half_w = rng.uniform(*d.streak_width) * size / 2.0
        half_l = rng.uniform(*d.streak_length) * size / 2.0
        alpha = torch.exp(-0.5 * (across / half_w) ** 2 * 4.0)  # soft-edged band
        alpha = alpha * (1.0 - (along.abs() / half_l) ** 2).clamp(min=0.0)
        return (alpha * (0.5 + 0.6 * _smooth_noise(rng, 8, size, device))).clamp(0.0, 1.0)
    field = _smooth_noise(rng, int(rng.integers(3, 7)), size, device)
    area = rng.uniform(*d.blob_area)
    threshold = torch.quantile(field.flatten(), 1.0 - area)
    return ((field - threshold) / 0.08).clamp(0.0, 1.0)


def add_distractors(images: torch.Tensor, masks: torch.Tensor, rng: np.random.Generator,
                    d: Distractors | None = None) -> torch.Tensor:
    """A copy of a batch (images (N, 3, S, S) RGB float in [0, 1], masks (N, S, S)) with
    distractors painted where the mask is 0 inside the content disc; tool pixels and the
    black surround are unchanged, the masks stay as they are. Draws from rng only."""
    d = d or Distractors()
    _check_batch(images, masks)
    x = images.float().clone()
    size = x.shape[-1]
    free = ((masks == 0) & (x.amax(dim=1) > 0.01)).float()  # background inside the disc
    for i in np.flatnonzero(rng.random(x.shape[0]) < d.share):
        for _ in range(int(rng.integers(1, d.max_count + 1))):
            alpha = (_distractor_alpha(rng, d, size, x.device) * rng.uniform(*d.opacity)
                     * free[i])
            yellow = rng.uniform(0.0, 1.0)  # 0: white fascia or glare, 1: yellow fat
            colour = torch.tensor([1.0, 1.0 - 0.12 * yellow, 1.0 - 0.45 * yellow],
                                  device=x.device) * rng.uniform(*d.value)
            texture = 0.75 + 0.25 * _smooth_noise(rng, 20, size, x.device)  # lobules
            paint = colour.view(3, 1, 1) * texture
            x[i] = x[i] * (1.0 - alpha) + paint * alpha
    return x.clamp(0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ToolRecolour:
    """Another material for the tools of `share` of the frames: their pixels multiplied by a
    factor drawn log-uniformly in `factor` (below 1: darker, black jaws; above: brighter) and
    a per-channel tint within 1 +- `tint`; with `part_share`, only the tool pixels within a
    disc round a random tool pixel, of radius `part_radius` times the square's side S (a
    part of the tool: jaws, a wrist). The edge is blended over `edge_px` px."""

    share: float = 0.5
    factor: tuple[float, float] = (0.12, 1.3)
    tint: float = 0.15
    part_share: float = 0.5
    part_radius: tuple[float, float] = (0.04, 0.2)
    edge_px: int = 3

    def __post_init__(self) -> None:
        if not (0.0 < self.factor[0] <= self.factor[1] and 0.0 <= self.tint < 1.0
                and 0.0 < self.part_radius[0] <= self.part_radius[1]
                and 0.0 <= self.share <= 1.0 and 0.0 <= self.part_share <= 1.0
                and self.edge_px >= 0):
            raise ValueError(f"ToolRecolour: factor and part_radius must be 0 < lo <= hi, tint "
                             f"in [0, 1), share and part_share in [0, 1], edge_px >= 0; got "
                             f"{self}")


def recolour_tools(images: torch.Tensor, masks: torch.Tensor, rng: np.random.Generator,
                   r: ToolRecolour | None = None) -> torch.Tensor:
    """A copy of a batch (images (N, 3, S, S) RGB float in [0, 1], masks (N, S, S)) whose
    tools have another colour in some frames (ToolRecolour); the background and the masks are
    unchanged. Draws from rng only."""
    r = r or ToolRecolour()
    _check_batch(images, masks)
    x = images.float().clone()
    size = x.shape[-1]
    tool = (masks > 0).float()
    k = 2 * (int(r.edge_px) // 2) + 1  # odd, for a centred box
    log_lo, log_hi = np.log(r.factor[0]), np.log(r.factor[1])
    axis = torch.arange(size, dtype=torch.float32, device=x.device)
    yy, xx = torch.meshgrid(axis, axis, indexing="ij")
    for i in np.flatnonzero(rng.random(x.shape[0]) < r.share):
        region = tool[i]
        if not bool(region.any()):
            continue
        if rng.random() < r.part_share:
            ys, xs = torch.nonzero(region, as_tuple=True)
            j = int(rng.integers(len(xs)))
            radius = rng.uniform(*r.part_radius) * size
            region = region * (((xx - xs[j]) ** 2 + (yy - ys[j]) ** 2) <= radius ** 2).float()
        # the edge blended inside the tool only: the background keeps its pixels
        alpha = F.avg_pool2d(region[None, None], k, stride=1, padding=k // 2)[0, 0] * tool[i]
        gain = float(np.exp(rng.uniform(log_lo, log_hi)))
        tint = torch.from_numpy(rng.uniform(1.0 - r.tint, 1.0 + r.tint, 3)).float()
        recoloured = x[i] * (gain * tint.to(x.device)).view(3, 1, 1)
        x[i] = x[i] * (1.0 - alpha) + recoloured * alpha
    return x.clamp(0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class Surfaces:
    """A new background for `share` of the frames. In `structure_share` of them the old
    background's luminance (its walls, board, pegs, folds, and the light on them), in half of
    those inverted, through a ramp between two random colours; in the others a fresh surface:
    a base colour, with `two_tone_share` a second one blended in by a smooth field, a coarse
    texture of relative amplitude up to `coarse`, a fine one up to `fine`, lit by the image's
    own smoothed luminance (the light's fall-off), flattened towards uniform light by a
    random share up to `flatten`. Colours of any hue, HSV saturation in `saturation`, value
    in `value`; per-pixel grain up to `grain` (sigma); with `shadow_share` the tools' mask,
    shifted by up to `shadow_shift` of the side S and blurred by `shadow_blur_px`, darkens
    it by a factor in `shadow_depth`; the tools' edge pixels take some of it through a matte
    blurred by `edge_px` (px). The saturation stays above 0.35: a greyer surface is what steel
    tools look like (models/README.md, "Surfaces")."""

    share: float = 0.5
    saturation: tuple[float, float] = (0.35, 0.8)
    value: tuple[float, float] = (0.25, 0.95)
    two_tone_share: float = 0.4
    coarse: float = 0.3
    fine: float = 0.15
    grain: float = 0.03
    flatten: float = 0.8
    shadow_share: float = 0.4
    shadow_shift: float = 0.12
    shadow_blur_px: tuple[float, float] = (2.0, 10.0)
    shadow_depth: tuple[float, float] = (0.25, 0.7)
    edge_px: float = 1.0
    structure_share: float = 0.5

    def __post_init__(self) -> None:
        shares = (self.share, self.two_tone_share, self.flatten, self.shadow_share,
                  self.structure_share)
        ranges = (self.saturation, self.value, self.shadow_depth)
        if not (all(0.0 <= v <= 1.0 for v in shares)
                and all(0.0 <= lo <= hi <= 1.0 for lo, hi in ranges)
                and 0.0 <= self.shadow_blur_px[0] <= self.shadow_blur_px[1]
                and min(self.coarse, self.fine, self.grain, self.shadow_shift,
                        self.edge_px) >= 0.0):
            raise ValueError(f"Surfaces: shares and the saturation, value and shadow_depth "
                             f"ranges must lie in [0, 1] (lo <= hi), the amplitudes, the shift "
                             f"and the blur be >= 0; got {self}")


def _hsv_to_rgb(h: float, s: float, v: float) -> torch.Tensor:
    """(3,) RGB in [0, 1] of a colour given as hue [0, 1), saturation and value in [0, 1]."""
    k = (np.array([5.0, 3.0, 1.0]) + 6.0 * h) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return torch.from_numpy(rgb).float()


def _blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """(C, S, S) Gaussian-blurred with sigma (px; separable, reflected edges)."""
    if sigma <= 0.0:
        return img
    r = max(1, int(3.0 * sigma))
    t = torch.arange(-r, r + 1, dtype=torch.float32, device=img.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    c = img.shape[0]
    x = F.pad(img[None], (r, r, 0, 0), mode="reflect")
    x = F.conv2d(x, k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    x = F.pad(x, (0, 0, r, r), mode="reflect")
    return F.conv2d(x, k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)[0]


def repaint_surfaces(images: torch.Tensor, masks: torch.Tensor, rng: np.random.Generator,
                     s: Surfaces | None = None) -> torch.Tensor:
    """A copy of a batch (images (N, 3, S, S) RGB float in [0, 1], masks (N, S, S)) whose
    background inside the content disc (mask 0, any channel above 0.01) is a new random
    surface in some frames (Surfaces); the tool pixels (but for the matte at their edge), the
    black surround and the masks are unchanged. Draws from rng only."""
    s = s or Surfaces()
    _check_batch(images, masks)
    x = images.float().clone()
    size = x.shape[-1]
    lum_w = torch.tensor([0.299, 0.587, 0.114], device=x.device).view(3, 1, 1)
    for i in np.flatnonzero(rng.random(x.shape[0]) < s.share):
        inside = x[i].amax(dim=0) > 0.01
        free = (masks[i] == 0) & inside
        if not bool(free.any()):
            continue
        lum = (x[i] * lum_w).sum(dim=0)
        flat = rng.uniform(0.0, s.flatten)  # drawn for every frame: a seed's draws stay put

        def colour() -> torch.Tensor:
            return _hsv_to_rgb(rng.random(), rng.uniform(*s.saturation),
                               rng.uniform(*s.value)).to(x.device).view(3, 1, 1)

        if rng.random() < s.structure_share:
            # the old background's structure (walls, board, pegs, tissue folds) through a
            # random two-colour ramp of its luminance, in some frames inverted: a dark wall
            # becomes a light one
            lo, hi = lum[free].quantile(0.02), lum[free].quantile(0.98)
            t = ((lum - lo) / (hi - lo).clamp(min=0.02)).clamp(0.0, 1.0)
            if rng.random() < 0.5:
                t = 1.0 - t
            t = t ** rng.uniform(0.6, 1.6)
            low, high = colour(), colour()  # the ramp's ends, each of any hue and value
            paint = low + (high - low) * t
        else:
            # the render's light: its luminance smoothed, scaled to 1 at its bright end,
            # flattened towards uniform light by `flat`
            light = _blur(lum[None], size / 10.0)[0]
            light = light / light[inside].quantile(0.98).clamp(min=0.05)
            light = (1.0 - flat) * light.clamp(0.0, 1.0) + flat
            paint = _fresh_surface(rng, s, size, light, colour, x.device)
        if rng.random() < s.shadow_share and bool((masks[i] > 0).any()):
            dy, dx = (rng.uniform(-s.shadow_shift, s.shadow_shift, 2) * size).astype(int)
            shadow = torch.roll((masks[i] > 0).float(), (int(dy), int(dx)), dims=(0, 1))
            shadow = _blur(shadow[None], rng.uniform(*s.shadow_blur_px))[0].clamp(0.0, 1.0)
            paint = paint * (1.0 - rng.uniform(*s.shadow_depth) * shadow)
        grain = torch.from_numpy(rng.normal(0.0, rng.uniform(0.0, s.grain),
                                            (3, size, size))).float().to(x.device)
        # a matte, not a cut: the tool's edge pixels, which hold some of the old background,
        # take some of the new one (a pasted edge is a cue real frames never have)
        alpha = torch.where(free, 1.0, _blur(free[None].float(), s.edge_px)[0]) * inside
        x[i] = x[i] * (1.0 - alpha) + (paint + grain).clamp(0.0, 1.0) * alpha
    return x.clamp(0.0, 1.0)


def _fresh_surface(rng: np.random.Generator, s: Surfaces, size: int, light: torch.Tensor,
                   colour, device: torch.device | str) -> torch.Tensor:
    """(3, S, S) a new surface: one or two random colours (`colour()` draws one, (3, 1, 1)),
    coarse and fine texture, under `light` (S, S)."""
    paint = colour().expand(3, size, size)
    if rng.random() < s.two_tone_share:
        field = _smooth_noise(rng, int(rng.integers(2, 6)), size, device)
        blend = ((field - rng.uniform(0.3, 0.7)) * rng.uniform(3.0, 12.0) + 0.5).clamp(0.0, 1.0)
        paint = paint * (1.0 - blend) + colour() * blend
    texture = (1.0 + rng.uniform(0.0, s.coarse) * 2.0
               * (_smooth_noise(rng, int(rng.integers(3, 9)), size, device) - 0.5)
               + rng.uniform(0.0, s.fine) * 2.0
               * (_smooth_noise(rng, int(rng.integers(20, 61)), size, device) - 0.5))
    return paint * texture * light
