"""Training the U-Net (the paper, "Instrument segmentation"): SGD with momentum 0.9 or Adam (the
paper names no optimizer), LR halved every `halve_every` epochs, batch 4, left-right flips,
optionally online augmentation (`vision.augmentation`: rotation, zoom, photometry), soft IoU
loss, optionally plus a per-pixel cross-entropy (`ce_weight`), optionally an exponential
moving average of the weights (what is then validated and saved: it smooths the
epoch-to-epoch swing of what the last steps saw); validation tool IoU every epoch;
checkpoints (last.pt to resume, best.pt = the weights file), a CSV/JSON log and a loss curve
PNG."""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from endo_drake.vision.augmentation import (
    Augmentation,
    Distractors,
    Surfaces,
    ToolRecolour,
    add_distractors,
    augment_batch,
    recolour_tools,
    repaint_surfaces,
)
from endo_drake.vision.segmentation import save_weights
from endo_drake.vision.unet import (
    COMPACT,
    UNet,
    UNetConfig,
    cross_entropy_loss,
    deepen,
    revive_dead_channels,
    soft_iou_loss,
    thin_full_res,
    widen,
)

__all__ = ["TrainConfig", "small_part_weights", "tool_iou", "train"]


@dataclasses.dataclass
class TrainConfig:
    """Hyper-parameters (defaults: the paper's)."""

    epochs: int = 100
    lr: float = 1e-2
    halve_every: int = 10
    batch: int = 4
    momentum: float = 0.9
    optimizer: str = "sgd"  # "sgd" (with momentum) or "adam"
    flips: bool = True
    augment: bool = False  # online rotation, zoom and photometry (vision.augmentation)
    # the online augmentation's ranges (with augment; vision.augmentation.Augmentation)
    augmentation: Augmentation = dataclasses.field(default_factory=Augmentation)
    # > 0: this share of the frames gets bright tissue painted over its background
    # (vision.augmentation.add_distractors: white fat, fascia, glare; labelled background)
    distractors: float = 0.0
    # share of the frames whose tools (or a part of them) get another colour
    # (vision.augmentation.recolour_tools: black jaws on a silver tool, and the reverse)
    tool_recolour: float = 0.0
    # share of the frames whose background is painted anew, its own structure in random
    # colours or a fresh surface, some with the tools' shadow (vision.augmentation.
    # repaint_surfaces)
    surfaces: float = 0.0
    # also save each epoch's weights as epoch_NN.pt (to measure them on other data later)
    keep_epochs: bool = False
    # > 0: validate and save an exponential moving average of the weights (and BN
    # statistics), updated every step with this decay (0.999: a horizon of about 1000 steps)
    ema_decay: float = 0.0
    # the training masks are each pixel's tool coverage, 0..255 (`load_pair_8bit(coverage=
    # True)`), and the loss's target is coverage / 255: an edge pixel half covered asks for
    # p = 0.5 instead of a hard 0 or 1 (validation masks stay 0/1)
    soft_masks: bool = False
    # > 0: the loss is the soft IoU plus ce_weight times the per-pixel cross-entropy
    # (`unet.cross_entropy_loss`; ours, not the paper's): the soft IoU alone hardly moves
    # pixels the model is confidently wrong about
    ce_weight: float = 0.0
    # > 1: in that cross-entropy, the pixels of each small tool part (a connected part of the
    # target's tool mask smaller than small_part_fraction of the image: a jaw's end at the
    # rim of the view, a tool only entering it) weigh this much (`small_part_weights`): in
    # the pooled soft IoU and the plain mean they count for almost nothing, and the models
    # learnt to give them p < 1e-4
    small_part_weight: float = 1.0
    small_part_fraction: float = 0.005
    # revive the dead ReLU channels of the blocks' first convolutions of the --init model
    # (`unet.revive_dead_channels`) before training
    revive: bool = False
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        """Refuse values out of range when the config is made (before any frame is read)."""
        if not 0.0 <= self.distractors <= 1.0:
            raise ValueError(f"distractors is a share of the frames, 0-1, got {self.distractors}")
        if not 0.0 <= self.tool_recolour <= 1.0:
            raise ValueError(f"tool_recolour is a share of the frames, 0-1, got "
                             f"{self.tool_recolour}")
        if not 0.0 <= self.surfaces <= 1.0:
            raise ValueError(f"surfaces is a share of the frames, 0-1, got {self.surfaces}")
        if not self.ce_weight >= 0.0:
            raise ValueError(f"ce_weight must be >= 0, got {self.ce_weight}")
        if not self.small_part_weight >= 1.0:
            raise ValueError(f"small_part_weight must be >= 1 (1: no weighting), got "
                             f"{self.small_part_weight}")
        if self.small_part_weight > 1.0 and self.ce_weight == 0.0:
            raise ValueError("small_part_weight weighs the cross-entropy: it needs ce_weight > 0")
        if not 0.0 < self.small_part_fraction < 1.0:
            raise ValueError(f"small_part_fraction is a share of the image, in (0, 1), got "
                             f"{self.small_part_fraction}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")


def tool_iou(logits: torch.Tensor, target: torch.Tensor) -> float:
    """IoU of the tool class of thresholded predictions over a batch (1.0 if both empty)."""
    pred = logits.argmax(dim=1).bool()
    t = target.bool()
    union = (pred | t).sum().item()
    return 1.0 if union == 0 else (pred & t).sum().item() / union


def small_part_weights(masks: np.ndarray, fraction: float = 0.005,
                       weight: float = 10.0) -> np.ndarray:
    """Per-pixel loss weights (N, H, W) float32 of bool tool masks (N, H, W): `weight` on the
    pixels of each tool part (8-connected) whose area is below `fraction` of the image's,
    1 elsewhere. Scale-free: the same parts are small at any resolution."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got shape {masks.shape}")
    out = np.ones(masks.shape, np.float32)
    limit = fraction * masks.shape[1] * masks.shape[2]
    for k, m in enumerate(masks):
        if not m.any():
            continue
        _, labels, stats, _ = cv2.connectedComponentsWithStats(m.view(np.uint8), connectivity=8)
        small = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] < limit) + 1
        if small.size:
            out[k][np.isin(labels, small)] = weight
    return out


def _batches(n: int, size: int, rng: np.random.Generator):
    order = rng.permutation(n)
    for i in range(0, n, size):
        yield order[i:i + size]


def train(images: np.ndarray, masks: np.ndarray, out_dir: str | Path,
          model_config: UNetConfig = COMPACT, config: TrainConfig | None = None,
          val_images: np.ndarray | None = None, val_masks: np.ndarray | None = None,
          resume: bool = False, progress: bool = True,
          init_weights: str | Path | None = None, record: dict | None = None) -> list[dict]:
    """Train on (N, 3, S, S) RGB images (float in [0, 1], or uint8 0..255: a quarter of the
    memory, each batch scaled) and (N, S, S) 0/1 masks (or coverage in 0..255 with
    `soft_masks`); returns the log.

    Writes out_dir/last.pt (resumable), best.pt (weights, best validation IoU, or the last
    epoch without validation), log.csv, log.json and loss.png. init_weights: a weights file
    to start from (fine-tuning) instead of a random initialization. record: plain values kept
    in best.pt and last.pt beside the weights (the CLI's: which frames of which sets were
    trained and validated on, and the file started from).
    """
    cfg = config or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if images.ndim != 4 or images.shape[1] != 3 or masks.shape != (images.shape[0],
                                                                    *images.shape[2:]):
        raise ValueError(f"images must be (N, 3, S, S) and masks (N, S, S); got "
                         f"{images.shape} and {masks.shape}")
    if not cfg.soft_masks and masks.size and masks.max() > 1:
        raise ValueError(f"masks hold values up to {masks.max()}, expected 0/1 (coverage "
                         f"masks in 0..255 need TrainConfig(soft_masks=True))")
    if val_masks is not None and np.size(val_masks) and np.max(val_masks) > 1:
        raise ValueError(f"validation masks hold values up to {np.max(val_masks)}, "
                         f"expected 0/1")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = torch.device(cfg.device)
    model = UNet(model_config).to(device)
    if init_weights is not None:  # fine-tune: start from a weights file of this config or
        # of a shallower one of it
        from endo_drake.vision.segmentation import Segmenter
        start_model = Segmenter.load(init_weights).model
        # the weights do not depend on the input's size (convolutions, adaptive pooling)
        source = dataclasses.replace(start_model.config, input_size=model_config.input_size)
        if source == model_config:
            model.load_state_dict(start_model.state_dict())
        elif dataclasses.replace(source, levels=model_config.levels,
                                 context_bins=model_config.context_bins,
                                 bottleneck_blocks=model_config.bottleneck_blocks
                                 ) == model_config:
            # a shallower model of this config or one without its context or residual
            # blocks: its levels, and new ones below them / the (new bottleneck's) context and
            # blocks starting as the identity
            model.load_state_dict(deepen(start_model.state_dict(), source, model_config))
        elif (dataclasses.replace(source, full_res_convs=model_config.full_res_convs)
              == model_config and source.full_res_convs > model_config.full_res_convs):
            # one convolution less at full resolution: the rest of the file's layers
            model.load_state_dict(thin_full_res(start_model.state_dict(), source,
                                                model_config))
        elif (dataclasses.replace(source, base_channels=model_config.base_channels)
              == model_config and source.base_channels < model_config.base_channels):
            # a narrower model of this config: the same function, with new channels to learn
            model.load_state_dict(widen(start_model.state_dict(), source, model_config))
        else:
            raise ValueError(f"{init_weights}: weights of config {source}, not {model_config} "
                             f"(or a shallower or narrower one of it, one without its "
                             f"context or with fewer residual blocks, or one with two "
                             f"full-resolution convolutions)")
    if cfg.revive and not resume:
        if init_weights is None:
            raise ValueError("revive needs init_weights (a trained model to revive)")
        revived = revive_dead_channels(model)
        if progress:
            print(f"revived {len(revived)} dead channels: {', '.join(revived) or 'none'}",
                  file=sys.stderr)
    # channels_last: a training step of the compact model at batch 4 takes 200 ms instead of
    # 235 ms on this 2-core CPU
    model.to(memory_format=torch.channels_last)
    if cfg.optimizer == "adam":
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    elif cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum)
    else:
        raise ValueError(f"optimizer must be 'sgd' or 'adam', got {cfg.optimizer!r}")
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, cfg.halve_every, gamma=0.5)
    log: list[dict] = []
    # -inf: a loss above 1 (the soft IoU plus a cross-entropy) still saves its first epoch
    start, best, ema_state = 0, -math.inf, None
    last = out / "last.pt"
    if resume and last.is_file():
        state = torch.load(last, map_location=device, weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        start, best, log = state["epoch"], state["best"], state["log"]
        rng = np.random.default_rng(cfg.seed + start)
        ema_state = state.get("ema")  # None: a checkpoint without one starts at its weights
    ema = _WeightAverage(model, cfg.ema_decay, ema_state) if cfg.ema_decay > 0 else None
    X = _image_tensor(images)
    Y = torch.from_numpy(np.ascontiguousarray(masks, dtype=np.uint8))
    for epoch in range(start, cfg.epochs):
        model.train()
        t0, losses = time.perf_counter(), []
        batches = list(_batches(len(X), cfg.batch, rng))
        drawn = -1
        for b, idx in enumerate(batches):
            x, y = _scaled(X[idx]).to(device), Y[idx].to(device)
            if cfg.flips:
                flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
                x[flip] = x[flip].flip(-1)
                y[flip] = y[flip].flip(-1)
            if cfg.surfaces > 0:
                x = repaint_surfaces(x, y, rng, Surfaces(share=cfg.surfaces))
            if cfg.distractors > 0:
                x = add_distractors(x, y, rng, Distractors(share=cfg.distractors))
            if cfg.tool_recolour > 0:
                x = recolour_tools(x, y, rng, ToolRecolour(share=cfg.tool_recolour))
            if cfg.augment:
                x, y = augment_batch(x, y, rng, cfg.augmentation)
            y = y.float().div_(255.0) if cfg.soft_masks else y.long()
            x = x.contiguous(memory_format=torch.channels_last)
            optimizer.zero_grad()
            logits = model(x)
            loss = soft_iou_loss(logits, y)
            if cfg.ce_weight > 0:
                weight = None
                if cfg.small_part_weight > 1.0:
                    hard = (y >= 0.5) if cfg.soft_masks else y.bool()
                    weight = torch.from_numpy(small_part_weights(
                        hard.cpu().numpy(), cfg.small_part_fraction,
                        cfg.small_part_weight)).to(device)
                loss = loss + cfg.ce_weight * cross_entropy_loss(logits, y, weight)
            loss.backward()
            optimizer.step()
            if ema is not None:
                ema.update(model)
            losses.append(float(loss.detach()))
            done = int(30 * (b + 1) / len(batches))
            if progress and done > drawn:  # redrawn 31 times an epoch, not after every batch
                drawn = done
                print(f"\repoch {epoch + 1}/{cfg.epochs} [{'#' * done}{'-' * (30 - done)}] "
                      f"loss {np.mean(losses):.4f}", end="", file=sys.stderr, flush=True)
        schedule.step()
        row = {"epoch": epoch + 1, "loss": float(np.mean(losses)),
               "lr": optimizer.param_groups[0]["lr"], "seconds": time.perf_counter() - t0}
        kept = model if ema is None else ema.model  # what is validated and saved
        if val_images is not None and val_masks is not None:
            row["val_iou"] = evaluate(kept, val_images, val_masks, device)
        log.append(row)
        if progress:
            extra = f" val IoU {row['val_iou']:.3f}" if "val_iou" in row else ""
            print(f"  ({row['seconds']:.1f} s){extra}", file=sys.stderr, flush=True)
        score = row.get("val_iou", -row["loss"])
        if score > best:
            best = score
            save_weights(kept, out / "best.pt", {"epoch": epoch + 1, "log": log,
                                                 **(record or {})})
        if cfg.keep_epochs:
            save_weights(kept, out / f"epoch_{epoch + 1:02d}.pt",
                         {"epoch": epoch + 1, "log": log, **(record or {})})
        torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                    "schedule": schedule.state_dict(), "epoch": epoch + 1, "best": best,
                    "log": log, **(record or {}),
                    **({} if ema is None else {"ema": ema.model.state_dict()})},
                   last)
        _write_log(log, out)
    return log


class _WeightAverage:
    """Exponential moving average of a model's floating-point parameters and buffers (BN
    running statistics): avg <- decay * avg + (1 - decay) * current, after every step."""

    def __init__(self, model: UNet, decay: float, state: dict | None = None) -> None:
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        if state is not None:
            self.model.load_state_dict(state)
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: UNet) -> None:
        current = model.state_dict()
        for key, avg in self.model.state_dict().items():
            if avg.is_floating_point():
                avg.mul_(self.decay).add_(current[key].detach(), alpha=1.0 - self.decay)
            else:
                avg.copy_(current[key])


@torch.inference_mode()
def evaluate(model: UNet, images: np.ndarray, masks: np.ndarray,
             device: torch.device | str = "cpu", batch: int = 8) -> float:
    """Tool IoU over a set (pixels pooled); images as train() takes them."""
    model.eval()
    inter = union = 0
    for i in range(0, len(images), batch):
        x = _scaled(_image_tensor(images[i:i + batch]))
        pred = model(x.to(device)).argmax(dim=1).cpu().bool()
        t = torch.from_numpy(np.asarray(masks[i:i + batch]) > 0)
        inter += int((pred & t).sum())
        union += int((pred | t).sum())
    return 1.0 if union == 0 else inter / union


def _image_tensor(images: np.ndarray) -> torch.Tensor:
    """The images as a tensor without a copy: uint8 stays uint8, anything else float32."""
    dtype = np.uint8 if images.dtype == np.uint8 else np.float32
    return torch.from_numpy(np.ascontiguousarray(images, dtype=dtype))


def _scaled(x: torch.Tensor) -> torch.Tensor:
    """A batch as float32 in [0, 1]."""
    return x.float().div_(255.0) if x.dtype == torch.uint8 else x


def _write_log(log: list[dict], out: Path) -> None:
    keys = sorted({k for row in log for k in row})
    with open(out / "log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(log)
    (out / "log.json").write_text(json.dumps(log, indent=1) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["epoch"] for r in log], [r["loss"] for r in log], label="training loss")
    if any("val_iou" in r for r in log):
        ax.plot([r["epoch"] for r in log], [1 - r.get("val_iou", np.nan) for r in log],
                label="1 - validation IoU")
    ax.set(xlabel="epoch", ylabel="soft IoU loss", title="U-Net training")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=100)
    plt.close(fig)
