"""The paper's U-Net for tool-background segmentation and its soft IoU loss (seed: "Instrument
segmentation").

Blocks are two Conv3x3 + ReLU + BatchNorm; the encoder halves the resolution and doubles the
channels at each level, the decoder mirrors it with skip connections; layers with at least 512
channels have dropout 0.5. Two output classes (background, tool). The paper's configuration
has 32 channels in the first layer; the compact one, the CPU default, fewer. Same code.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

__all__ = ["COMPACT", "CONFIGS", "PAPER", "UNet", "UNetConfig", "deepen", "soft_iou_loss"]


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """name, channels of the first layer, number of levels (the input side must be divisible
    by 2 ** (levels - 1)), dropout probability in layers with >= dropout_from channels, and
    the side of the square input the model works at."""

    name: str
    base_channels: int
    levels: int = 5
    dropout: float = 0.5
    dropout_from: int = 512
    input_size: int = 256

    def channels(self) -> list[int]:
        """Channels of each level."""
        return [self.base_channels * 2**i for i in range(self.levels)]


PAPER = UNetConfig("paper", 32, 5)
COMPACT = UNetConfig("compact", 8, 4)
CONFIGS = {c.name: c for c in (PAPER, COMPACT)}


class _Block(nn.Sequential):
    def __init__(self, cin: int, cout: int, dropout: float) -> None:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True),
                                   nn.BatchNorm2d(cout), nn.Conv2d(cout, cout, 3, padding=1),
                                   nn.ReLU(inplace=True), nn.BatchNorm2d(cout)]
        if dropout > 0:
            layers.append(nn.Dropout2d(dropout))
        super().__init__(*layers)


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
        for c in ch:
            self.down.append(_Block(cin, c, drop(c)))
            cin = c
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for c in reversed(ch[:-1]):
            self.up.append(nn.ConvTranspose2d(cin, c, 2, stride=2))
            self.merge.append(_Block(2 * c, c, drop(c)))
            cin = c
        self.head = nn.Conv2d(cin, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < len(self.down) - 1:
                skips.append(x)
                x = self.pool(x)
        for up, merge, skip in zip(self.up, self.merge, reversed(skips), strict=True):
            x = merge(torch.cat([up(x), skip], dim=1))
        return self.head(x)


def deepen(state_dict: dict, source: UNetConfig, target: UNetConfig) -> dict:
    """Weights of a `source` U-Net placed in a deeper `target` one of the same first-layer
    width (fine-tuning a trained model with a larger receptive field): the encoder levels,
    the decoder levels above the new ones and the head are copied; the new levels keep the
    target's initialization. Returns the target's state dict (a new one)."""
    if target.base_channels != source.base_channels or target.levels < source.levels:
        raise ValueError(f"cannot deepen {source} into {target}: same base channels and at "
                         f"least as many levels needed")
    extra = target.levels - source.levels
    out = UNet(target).state_dict()
    for key, value in state_dict.items():
        group, _, rest = key.partition(".")
        if group in ("up", "merge"):  # decoder level i of the source is i + extra here
            index, _, rest = rest.partition(".")
            key = f"{group}.{int(index) + extra}.{rest}"
        if out[key].shape != value.shape:
            raise ValueError(f"{key}: shape {tuple(value.shape)} does not fit "
                             f"{tuple(out[key].shape)}")
        out[key] = value.clone()
    return out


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
