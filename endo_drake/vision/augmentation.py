"""Online augmentation of training batches (`endo-drake train --augment`): every epoch sees
each frame differently, on top of the randomization baked into a data set.

Geometric: a rotation of the square about its centre (the content disc's centre: the disc
stays where it is, tools enter from every side) and, in some frames, a zoom towards a random
point (tools closer to the scope, larger than the renders make them). Photometric: brightness,
contrast, gamma, saturation (grey in some frames), a small hue rotation. The black surround
stays black. Pure torch; images (N, 3, S, S) RGB float in [0, 1], masks (N, S, S).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["Augmentation", "augment_batch"]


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


def augment_batch(images: torch.Tensor, masks: torch.Tensor, rng: np.random.Generator,
                  aug: Augmentation | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A randomly transformed copy of a batch: (images (N, 3, S, S) float in [0, 1], masks
    (N, S, S) of the masks' dtype). Draws from rng only (deterministic for its state)."""
    a = aug or Augmentation()
    if images.ndim != 4 or images.shape[1] != 3 or masks.shape != (images.shape[0],
                                                                    *images.shape[2:]):
        raise ValueError(f"images must be (N, 3, S, S) and masks (N, S, S); got "
                         f"{tuple(images.shape)} and {tuple(masks.shape)}")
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
