"""The paper's U-Net for tool-background segmentation and its soft IoU loss (the paper, "Instrument
segmentation").

Blocks are two Conv3x3 + ReLU + BatchNorm (`block="relu_bn"`, the paper's); the encoder
halves the resolution and doubles the channels at each level, the decoder mirrors it with
skip connections; layers with at least 512 channels have dropout 0.5. Two output classes
(background, tool). The paper's configuration has 32 channels in the first layer; the compact
one, the CPU default, fewer. Same code.

Optionally (`block="bn_relu"`, ours) the blocks are Conv3x3 + BatchNorm + ReLU: the
normalization comes before the ReLU, so every channel's input to it has zero mean and unit
variance over each batch and fires on part of every batch. With ReLU before BatchNorm a channel
whose pre-activations all turn negative outputs zero, gets no gradient and stays dead: half of
the first layer of every file trained that way died (`dead_relu_channels`).

Optionally (`context_bins`, ours, not the paper's) the bottleneck gets the whole image's
context by pyramid pooling: its features averaged over b x b cells for each b, each mapped by
a 1x1 convolution, upsampled and added back through a zero-initialized 1x1 convolution, so a
model given it starts as the same function and learns to use it. A 4-level compact U-Net sees
about 100 pixels of its 256-pixel input around each pixel: the inside of a shaft close to the
lens has no edge that near.

Optionally (`full_res_convs=1`, ours) the two blocks at the input's full resolution (the first
encoder block and the last decoder block) have one 3x3 convolution instead of two: a 5-level
compact model then costs about what the 4-level one does (the full-resolution level, 8 channels
at 256 x 256, is a third of its time), with the 5-level model's depth and field of view.
`models/training/compact5_thin/best.pt` is such a model (models/README.md: fine-tuned from a
two-convolution file, its tips lag until the thinned layers relearn the tools' thin ends).

Optionally (`bottleneck_blocks`, ours) the bottleneck, after its context, gets residual blocks
x + conv(BN(ReLU(conv_d(x)))) with dilations 1, 2, 4, 1, ... and the second convolution
zero-initialized (the identity at the start): capacity where a feature sees the whole image,
added to a trained model without changing what it computes.
"""

from __future__ import annotations

import copy
import dataclasses
import re

import torch
from torch import nn

__all__ = ["BLOCKS", "COMPACT", "CONFIGS", "PAPER", "ReluActivity", "UNet", "UNetConfig",
           "cross_entropy_loss", "dead_channels", "dead_relu_channels", "deepen",
           "fused_for_inference", "revive_dead_channels", "soft_iou_loss", "thin_full_res",
           "widen"]


# each block's layer order: "relu_bn" Conv -> ReLU -> BatchNorm (the paper's), "bn_relu"
# Conv -> BatchNorm -> ReLU (ours: a channel cannot die)
BLOCKS = ("relu_bn", "bn_relu")


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """name, channels of the first layer, number of levels (the input side must be divisible
    by 2 ** (levels - 1)), dropout probability in layers with >= dropout_from channels, the
    side of the square input the model works at, and the cells per side of the bottleneck's
    pyramid pooling (empty: none, the paper's U-Net), the residual blocks after it (0: none,
    the paper's), the order in each block's layers (`BLOCKS`), and the 3x3 convolutions of the
    two full-resolution blocks (2, the paper's, or 1)."""

    name: str
    base_channels: int
    levels: int = 5
    dropout: float = 0.5
    dropout_from: int = 512
    input_size: int = 256
    context_bins: tuple[int, ...] = ()
    bottleneck_blocks: int = 0
    block: str = "relu_bn"
    full_res_convs: int = 2

    def __post_init__(self) -> None:
        if self.block not in BLOCKS:
            raise ValueError(f"block must be one of {', '.join(BLOCKS)}, got {self.block!r}")
        if self.full_res_convs not in (1, 2):
            raise ValueError(f"full_res_convs must be 1 or 2, got {self.full_res_convs!r}")
        object.__setattr__(self, "context_bins", tuple(int(b) for b in self.context_bins))
        if any(b < 1 for b in self.context_bins):
            raise ValueError(f"context_bins must be >= 1, got {self.context_bins}")
        if int(self.bottleneck_blocks) != self.bottleneck_blocks or self.bottleneck_blocks < 0:
            raise ValueError(f"bottleneck_blocks must be an integer >= 0, got "
                             f"{self.bottleneck_blocks}")
        if int(self.levels) != self.levels or self.levels < 1 or self.base_channels < 1:
            raise ValueError(f"levels and base_channels must be >= 1, got {self.levels}, "
                             f"{self.base_channels}")
        step = 2 ** (self.levels - 1)  # every level halves the image
        if int(self.input_size) != self.input_size or self.input_size < 2 * step or \
                self.input_size % step:
            raise ValueError(f"input_size must be a multiple of {step} (2^(levels - 1)) and "
                             f">= {2 * step}, got {self.input_size}")

    def channels(self) -> list[int]:
        """Channels of each level."""
        return [self.base_channels * 2**i for i in range(self.levels)]


PAPER = UNetConfig("paper", 32, 5)
COMPACT = UNetConfig("compact", 8, 4)
CONFIGS = {c.name: c for c in (PAPER, COMPACT)}


class _Block(nn.Sequential):
    """`convs` (1 or 2) Conv3x3 layers, each with a ReLU and a BatchNorm in `order`, then
    dropout if > 0: the convolutions are layers 0 and 3."""

    def __init__(self, cin: int, cout: int, dropout: float, order: str = "relu_bn",
                 convs: int = 2) -> None:
        layers: list[nn.Module] = []
        for c in (cin, cout)[:convs]:
            act, norm = nn.ReLU(inplace=True), nn.BatchNorm2d(cout)
            layers += [nn.Conv2d(c, cout, 3, padding=1),
                       *((act, norm) if order == "relu_bn" else (norm, act))]
        if dropout > 0:
            layers.append(nn.Dropout2d(dropout))
        super().__init__(*layers)


class _Context(nn.Module):
    """Pyramid pooling: x + fuse(concat(up(relu(conv(avgpool_b(x)))) for b in bins)), fuse
    zero-initialized (identity at the start)."""

    def __init__(self, channels: int, bins: tuple[int, ...]) -> None:
        super().__init__()
        self.bins = bins
        branch = max(channels // 2, 1)
        self.branches = nn.ModuleList(nn.Conv2d(channels, branch, 1) for _ in bins)
        self.fuse = nn.Conv2d(branch * len(bins), channels, 1)
        nn.init.zeros_(self.fuse.weight)
        nn.init.zeros_(self.fuse.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        parts = [nn.functional.interpolate(
            torch.relu(conv(nn.functional.adaptive_avg_pool2d(x, b))), size=size,
            mode="bilinear", align_corners=False) for b, conv in zip(self.bins, self.branches,
                                                                     strict=True)]
        return x + self.fuse(torch.cat(parts, dim=1))


class _Residual(nn.Module):
    """x + conv(BN(ReLU(conv_dilated(x)))), the last convolution zero-initialized (the
    identity at the start)."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation),
            nn.ReLU(inplace=True), nn.BatchNorm2d(channels),
            nn.Conv2d(channels, channels, 3, padding=1))
        nn.init.zeros_(self.body[3].weight)
        nn.init.zeros_(self.body[3].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class UNet(nn.Module):
    """U-Net: (N, 3, H, W) image in [0, 1] -> (N, 2, H, W) class logits."""

    def __init__(self, config: UNetConfig = COMPACT) -> None:
        super().__init__()
        self.config = config
        ch = config.channels()

        def drop(c: int) -> float:
            return config.dropout if c >= config.dropout_from else 0.0

        self.down = nn.ModuleList()
        cin = 3
        full = config.full_res_convs  # convolutions of the full-resolution blocks
        for i, c in enumerate(ch):
            self.down.append(_Block(cin, c, drop(c), config.block, full if i == 0 else 2))
            cin = c
        self.pool = nn.MaxPool2d(2)
        self.context = _Context(cin, config.context_bins) if config.context_bins else None
        self.residual = nn.Sequential(*(_Residual(cin, (1, 2, 4)[i % 3])
                                        for i in range(config.bottleneck_blocks)))
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for i, c in enumerate(reversed(ch[:-1])):
            self.up.append(nn.ConvTranspose2d(cin, c, 2, stride=2))
            self.merge.append(_Block(2 * c, c, drop(c), config.block,
                                     full if i == len(ch) - 2 else 2))
            cin = c
        self.head = nn.Conv2d(cin, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < len(self.down) - 1:
                skips.append(x)
                x = self.pool(x)
        if self.context is not None:
            x = self.context(x)
        x = self.residual(x)
        for up, merge, skip in zip(self.up, self.merge, reversed(skips), strict=True):
            x = merge(torch.cat([up(x), skip], dim=1))
        return self.head(x)


def fused_for_inference(model: UNet) -> UNet:
    """A copy of a model in eval mode that computes the same with each block's BatchNorm
    folded into the convolution before it (the `bn_relu` order: Conv -> BN is one affine map
    in eval mode); a `relu_bn` model is copied unfused (its BatchNorm follows a ReLU). For
    inference only: the copy has no BatchNorm to train."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval
    out = copy.deepcopy(model).eval()
    if model.config.block != "bn_relu":
        return out
    for block in [*out.down, *out.merge]:
        for i in (0, 3)[:sum(isinstance(m, nn.Conv2d) for m in block)]:
            block[i] = fuse_conv_bn_eval(block[i], block[i + 1])
            block[i + 1] = nn.Identity()
    return out


def deepen(state_dict: dict, source: UNetConfig, target: UNetConfig) -> dict:
    """Weights of a `source` U-Net placed in a deeper `target` one of the same first-layer
    width, or one with the bottleneck context or more of the bottleneck's residual blocks than
    the source has (fine-tuning a trained model with a larger receptive field): the encoder
    levels, the decoder levels above the new ones, the head and the source's residual blocks
    are copied; the new levels, the new context module and the new residual blocks keep the
    target's initialization (the context's and the blocks' is the identity). A source's
    context and residual blocks sit at its bottleneck: a deeper target has a new bottleneck,
    so they are dropped there (the target's start as the identity). Returns the target's
    state dict (a new one)."""
    if target.base_channels != source.base_channels or target.levels < source.levels:
        raise ValueError(f"cannot deepen {source} into {target}: same base channels and at "
                         f"least as many levels needed")
    if (source.context_bins and source.levels == target.levels
            and source.context_bins != target.context_bins):
        raise ValueError(f"cannot deepen {source} into {target}: a model with context keeps "
                         f"its bins at the same depth")
    if source.levels == target.levels and target.bottleneck_blocks < source.bottleneck_blocks:
        raise ValueError(f"cannot deepen {source} into {target}: fewer residual blocks at the "
                         f"same depth")
    extra = target.levels - source.levels
    out = UNet(target).state_dict()
    for key, value in state_dict.items():
        group, _, rest = key.partition(".")
        if group in ("context", "residual") and extra > 0:  # the old bottleneck's
            continue
        if group in ("up", "merge"):  # decoder level i of the source is i + extra here
            index, _, rest = rest.partition(".")
            key = f"{group}.{int(index) + extra}.{rest}"
        if out[key].shape != value.shape:
            raise ValueError(f"{key}: shape {tuple(value.shape)} does not fit "
                             f"{tuple(out[key].shape)}")
        out[key] = value.clone()
    return out


def thin_full_res(state_dict: dict, source: UNetConfig, target: UNetConfig) -> dict:
    """Weights of a `source` U-Net with two convolutions in its full-resolution blocks placed
    in a `target` of the same config with one (`full_res_convs=1`): every layer is copied but
    the second convolution of those two blocks and its BatchNorm, which the target lacks. The
    target computes another function (each full-resolution block's output is now its first
    layer's), a start for fine-tuning, not a trained model. Returns the target's state dict
    (a new one)."""
    if (dataclasses.replace(source, full_res_convs=target.full_res_convs) != target
            or (source.full_res_convs, target.full_res_convs) != (2, 1)):
        raise ValueError(f"cannot thin {source} into {target}: the same config with 2 and 1 "
                         f"full-resolution convolutions needed")
    return {key: state_dict[key].clone() for key in UNet(target).state_dict()}


def widen(state_dict: dict, source: UNetConfig, target: UNetConfig) -> dict:
    """Weights of a `source` U-Net placed in a wider `target` one (more channels in every
    level, the same levels and context) that computes the same function: each layer's old
    channels keep their weights, the new ones start from the target's initialization, and
    every weight from a new channel into an old one is zero (so new features start unseen and
    grow by training). To test whether capacity limits a trained model without losing what it
    learned. Returns the target's state dict (a new one)."""
    if (dataclasses.replace(source, base_channels=target.base_channels) != target
            or target.base_channels < source.base_channels):
        raise ValueError(f"cannot widen {source} into {target}: same config with at least as "
                         f"many base channels needed")
    out = UNet(target).state_dict()
    for key, value in state_dict.items():
        new = out[key]
        if value.ndim == 0:  # num_batches_tracked
            out[key] = value.clone()
            continue
        # concatenated inputs: a merge block's first conv takes [upsampled, skip]; the
        # context's fuse takes its branches
        parts = {1: 2 if re.fullmatch(r"merge\.\d+\.0\.weight", key) else
                 len(source.context_bins) if key == "context.fuse.weight" else 1}
        old = []
        for d in range(value.ndim):
            n_s, n_t, k = value.shape[d], new.shape[d], parts.get(d, 1)
            if d >= 2 or n_s == n_t:
                old.append(torch.arange(n_s))
            else:
                old.append(torch.cat([j * (n_t // k) + torch.arange(n_s // k)
                                      for j in range(k)]))
        if value.ndim >= 2:  # from new channels into old ones: zero
            into, frm = (1, 0) if key.startswith("up.") else (0, 1)  # ConvTranspose: (in, out)
            fresh = torch.ones(new.shape[frm], dtype=torch.bool)
            fresh[old[frm]] = False
            index = [slice(None)] * new.ndim
            index[into], index[frm] = old[into][:, None], torch.nonzero(fresh)[:, 0][None]
            new[tuple(index)] = 0.0
        index = torch.meshgrid(*old, indexing="ij")
        new[index] = value
        out[key] = new
    return out


class ReluActivity:
    """Which channels of each ReLU of a module fire (output > 0) at some pixel, over every
    forward pass run inside `with ReluActivity(module) as activity:`; `activity.dead()` then
    gives the channels that never did. Works on a model and on its `fused_for_inference` copy
    (the same ReLU modules and names)."""

    def __init__(self, module: nn.Module) -> None:
        self._names = {m: n for n, m in module.named_modules() if isinstance(m, nn.ReLU)}
        self._fired: dict[str, torch.Tensor] = {}
        self._handles: list = []

    def _hook(self, module: nn.Module, _inputs, output: torch.Tensor) -> None:
        alive = (output > 0).any(dim=(0, 2, 3))
        name = self._names[module]
        self._fired[name] = self._fired[name] | alive if name in self._fired else alive

    def __enter__(self) -> ReluActivity:
        self._handles = [m.register_forward_hook(self._hook) for m in self._names]
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def dead(self) -> dict[str, list[int]]:
        """{ReLU module name: channel indices that never fired}, only the non-empty ones."""
        out = {}
        for name, alive in self._fired.items():
            idx = torch.nonzero(~alive)[:, 0].tolist()
            if idx:
                out[name] = idx
        return out


@torch.no_grad()
def dead_relu_channels(model: UNet, images: torch.Tensor, batch: int = 8
                       ) -> dict[str, list[int]]:
    """Channels of each ReLU that output zero at every pixel of every image given ((N, 3, H, W)
    floats in [0, 1], or uint8): measured on data, for either block order (`dead_channels`
    reads the BatchNorm statistics, which only the paper's order can). {ReLU module name:
    channel indices}, only the non-empty ones. The model is run in eval mode."""
    was_training = model.training
    model.eval()
    try:
        with ReluActivity(model) as activity:
            for i in range(0, len(images), batch):
                x = images[i:i + batch]
                model(x.float().div(255.0) if x.dtype == torch.uint8 else x.float())
    finally:
        model.train(was_training)
    return activity.dead()


def dead_channels(model: UNet, tol: float = 1e-4) -> dict[str, list[int]]:
    """Channels whose ReLU output never varies on the data the model was trained on: the
    BatchNorm after the ReLU holds a running variance below `tol` (a dead ReLU gets no
    gradient, so it stays dead). {BatchNorm module name: channel indices}, only the
    non-empty ones. In eval mode such a channel is also an amplifier: a rare non-zero input
    is scaled by gamma / sqrt(var + 1e-5), about 300."""
    out = {}
    for name, module in model.named_modules():
        if isinstance(module, nn.BatchNorm2d) and module.running_var is not None:
            idx = torch.nonzero(module.running_var < tol)[:, 0].tolist()
            if idx:
                out[name] = idx
    return out


@torch.no_grad()
def revive_dead_channels(model: UNet, tol: float = 1e-4, seed: int = 0) -> list[str]:
    """Give the dead channels at each block's first ReLU (`dead_channels`) new input weights
    and keep the model's function: a dead channel's BatchNorm outputs a constant c, which the
    block's second convolution sees as c times its weights; those weights go to zero and c
    times their sum into its bias, and the channel gets a random zero-mean filter (colour and
    edge contrasts: it fires on about half of the pixels of any image), a small positive bias
    and fresh BatchNorm statistics; its output weights then grow by training. The function is
    kept away from the image's 1-pixel border, where the zero padding made the constant a
    border marker; through the bottleneck's pooling that ring's change reaches every pixel a
    little (0.14 % of the 5-level candidate's predictions flip on test frames). Returns the
    revived channels as "module:index". In place; the new channels' BN statistics are
    placeholders until the model is trained."""
    gen = torch.Generator().manual_seed(seed)
    dead = dead_channels(model, tol)
    revived = []
    blocks = [(f"down.{i}", b) for i, b in enumerate(model.down)]
    blocks += [(f"merge.{i}", b) for i, b in enumerate(model.merge)]
    # a block with one convolution (`full_res_convs=1`) has no second one to take the dead
    # channel's constant: left as it is
    blocks = [(name, b) for name, b in blocks if len(b) > 3 and isinstance(b[3], nn.Conv2d)]
    if model.config.block != "relu_bn":
        raise ValueError(f"revive_dead_channels works on the paper's block order (relu_bn), "
                         f"not {model.config.block!r} (whose channels do not die)")
    for name, block in blocks:
        conv, bn, nxt = block[0], block[2], block[3]
        for c in dead.get(f"{name}.2", []):
            const = (bn.bias[c] - bn.weight[c] * bn.running_mean[c]
                     / torch.sqrt(bn.running_var[c] + bn.eps))
            nxt.bias += const * nxt.weight[:, c].sum(dim=(1, 2))
            nxt.weight[:, c] = 0.0
            w = torch.randn(conv.weight[c].shape, generator=gen)
            w -= w.mean()
            fan_in = w.numel()
            conv.weight[c] = w * (2.0 / fan_in) ** 0.5
            conv.bias[c] = 0.01
            bn.running_mean[c], bn.running_var[c] = 0.0, 1.0
            bn.weight[c], bn.bias[c] = 1.0, 0.0
            revived.append(f"{name}.2:{c}")
    return revived


def soft_iou_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """The paper's loss: 1 - soft IoU, averaged over the two classes (Rahman & Wang 2016).

    logits: (N, 2, H, W); target: (N, H, W) with 1 = tool, 0 = background. The IoU pools the
    batch's pixels: per image, a frame without tools scores eps / (eps + sum p) and rewards
    driving every tool probability to zero, which trained our models to miss tools. For hard
    (0/1) probabilities it equals 1 - the mean of the two classes' pooled IoU.
    """
    p_tool = torch.softmax(logits, dim=1)[:, 1]
    t = target.float()
    losses = []
    for p, y in ((p_tool, t), (1.0 - p_tool, 1.0 - t)):
        inter = (p * y).sum()
        union = (p + y - p * y).sum()
        losses.append((inter + eps) / (union + eps))
    return 1.0 - torch.stack(losses).mean()


def cross_entropy_loss(logits: torch.Tensor, target: torch.Tensor,
                       weight: torch.Tensor | None = None) -> torch.Tensor:
    """Per-pixel cross-entropy of the two classes, averaged over the batch's pixels (ours, not
    the paper's: `TrainConfig.ce_weight` adds it to the soft IoU loss).

    logits: (N, 2, H, W); target: (N, H, W), 0/1 integers, or floats in [0, 1] (each pixel's
    tool share: the cross-entropy towards that probability); weight: (N, H, W) per-pixel
    weights (None: all 1), the mean taken over weight x cross-entropy. The soft IoU's gradient
    with respect to a logit carries the softmax's p (1 - p), so a pixel the model is sure of
    and wrong about (a whole missed shaft at p = 0.01) barely moves it; the cross-entropy's
    gradient there is p - y, about -1.
    """
    if target.is_floating_point():
        t = target.clamp(0.0, 1.0)
        ce = nn.functional.cross_entropy(logits, torch.stack([1.0 - t, t], dim=1),
                                         reduction="none")
    else:
        ce = nn.functional.cross_entropy(logits, target.long(), reduction="none")
    if weight is None:
        return ce.mean()
    if weight.shape != ce.shape:
        raise ValueError(f"weight {tuple(weight.shape)} for targets {tuple(ce.shape)}")
    return (weight * ce).mean()
