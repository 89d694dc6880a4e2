"""RSS-Net (Kaul et al., IV 2020): a DeepLabv3+-style FCNN built only from depthwise-separable
convolutions, for 3-channel radar scans (channel 0 = newest scan).

Blocks, smallest first (each one small and composable, in the spirit of torchvision's
``models/segmentation``):

- ``SeparableConv``: depthwise 3x3 (optionally dilated) + BN + ReLU, then pointwise 1x1 + BN +
  ReLU. The depthwise part learns one spatial kernel per channel, so on the input it learns
  distinct kernels for each of the three scans (the temporal axis) before the pointwise part
  mixes them.
- ``Encoder``: five stages of separable convs with exactly four 2x2 max-pools between them
  (output stride 16); the first two stages use dilated convs for a wide receptive field at full
  resolution. Returns the 1/4 feature map (for the decoder) and the 1/16 one (for ASPP).
- ``ASPP``: 1x1 branch, separable 3x3 branches at dilations 6, 12, 18, and a global-average
  pooling branch; concatenated and reduced by a 1x1 conv to 256 channels.
- ``Decoder``: bilinear upsample of the ASPP output to 1/4, concatenation with a 48-channel 1x1
  projection of the 1/4 encoder features (256 + 48 = 304 channels), two separable convs, a 1x1
  to the class logits and bilinear upsampling to the input size.

Every channel count is scaled by ``width`` (1.0 = the paper's ~8M parameters; the numbers in
the docstrings are those at width 1.0). Input height and width must be divisible by 16.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

N_CLASSES = 7
OUTPUT_STRIDE = 16


def scaled(channels: int, width: float, minimum: int = 8) -> int:
    """``channels * width`` rounded to a multiple of 4 (at least ``minimum``)."""
    return max(minimum, int(round(channels * width / 4.0)) * 4)


class ConvBNReLU(nn.Sequential):
    """A 1x1 (pointwise) convolution + BatchNorm + ReLU."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__(nn.Conv2d(in_ch, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch),
                         nn.ReLU(inplace=True))


class SeparableConv(nn.Sequential):
    """Depthwise 3x3 (dilation ``dilation``) + BN + ReLU, then pointwise 1x1 + BN + ReLU.

    Spatial size is preserved (padding = dilation)."""

    def __init__(self, in_ch: int, out_ch: int, dilation: int = 1):
        super().__init__(
            nn.Conv2d(in_ch, in_ch, 3, padding=dilation, dilation=dilation, groups=in_ch, bias=False),
            nn.BatchNorm2d(in_ch),
            nn.ReLU(inplace=True),
            ConvBNReLU(in_ch, out_ch),
        )


@dataclass(frozen=True)
class EncoderStage:
    """One encoder stage: ``len(dilations)`` separable convs to ``channels`` channels."""

    channels: int
    dilations: tuple[int, ...]


# At width 1.0. Stages 1-2 (full and 1/2 resolution) are dilated; the later ones are not.
ENCODER_STAGES: tuple[EncoderStage, ...] = (
    EncoderStage(32, (1, 2)),            # 1/1
    EncoderStage(64, (1, 2)),            # 1/2
    EncoderStage(128, (1, 1)),           # 1/4  -> decoder's low-level features
    EncoderStage(256, (1, 1, 1)),        # 1/8
    EncoderStage(728, (1,) * 8 + (1,)),  # 1/16 -> ASPP (Xception-style middle flow)
    EncoderStage(1024, (1, 1)),          # 1/16 exit
)
POOL_AFTER = (0, 1, 2, 3)              # a 2x2 max-pool after these stages: 4 in all
LOW_LEVEL_STAGE = 2                    # its output (1/4) feeds the decoder


class Encoder(nn.Module):
    """Separable-conv stages with four max-pools; returns (features at 1/4, features at 1/16)."""

    def __init__(self, in_ch: int = 3, width: float = 1.0,
                 stages: tuple[EncoderStage, ...] = ENCODER_STAGES):
        super().__init__()
        self.stages = nn.ModuleList()
        ch = in_ch
        for spec in stages:
            out = scaled(spec.channels, width)
            layers = []
            for d in spec.dilations:
                layers.append(SeparableConv(ch, out, dilation=d))
                ch = out
            self.stages.append(nn.Sequential(*layers))
        self.pool = nn.MaxPool2d(2)
        self.low_level_channels = scaled(stages[LOW_LEVEL_STAGE].channels, width)
        self.out_channels = ch

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = x
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i == LOW_LEVEL_STAGE:
                low = x
            if i in POOL_AFTER:
                x = self.pool(x)
        return low, x


class ASPPPooling(nn.Module):
    """Global average pooling -> 1x1 conv + BN + ReLU -> broadcast back to the map's size."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        # No BatchNorm here: the pooled map is 1x1, so BN over a batch of one would fail.
        self.conv = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(F.adaptive_avg_pool2d(x, 1))
        return y.expand(-1, -1, x.shape[-2], x.shape[-1])


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1, separable 3x3 at ``rates``, image pooling;
    concatenated and reduced by a 1x1 conv to ``out_ch`` (256 at width 1.0)."""

    def __init__(self, in_ch: int, out_ch: int = 256, rates: tuple[int, ...] = (6, 12, 18)):
        super().__init__()
        branches: list[nn.Module] = [ConvBNReLU(in_ch, out_ch)]
        branches += [SeparableConv(in_ch, out_ch, dilation=r) for r in rates]
        branches.append(ASPPPooling(in_ch, out_ch))
        self.branches = nn.ModuleList(branches)
        self.project = ConvBNReLU(out_ch * len(branches), out_ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(torch.cat([b(x) for b in self.branches], dim=1))


class Decoder(nn.Module):
    """Upsample ASPP features to the 1/4 map, concatenate a 48-channel projection of the 1/4
    encoder features (256 + 48 = 304 channels at width 1.0), two separable convs, 1x1 to logits."""

    def __init__(self, low_ch: int, aspp_ch: int, n_classes: int, proj_ch: int = 48):
        super().__init__()
        self.project_low = ConvBNReLU(low_ch, proj_ch)
        self.fuse = nn.Sequential(SeparableConv(aspp_ch + proj_ch, aspp_ch),
                                  SeparableConv(aspp_ch, aspp_ch))
        self.classifier = nn.Conv2d(aspp_ch, n_classes, 1)

    def forward(self, low: torch.Tensor, aspp: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(aspp, size=low.shape[-2:], mode="bilinear", align_corners=False)
        return self.classifier(self.fuse(torch.cat([up, self.project_low(low)], dim=1)))


class RSSNet(nn.Module):
    """The whole network: (B, 3, H, W) float radar -> (B, n_classes, H, W) logits.

    H and W must be divisible by 16 (the output stride); anything else is a ValueError.
    """

    def __init__(self, width: float = 1.0, n_classes: int = N_CLASSES, in_ch: int = 3):
        super().__init__()
        if width <= 0:
            raise ValueError(f"width must be > 0, got {width}")
        self.width = width
        self.encoder = Encoder(in_ch, width)
        aspp_ch = scaled(256, width)
        self.aspp = ASPP(self.encoder.out_channels, aspp_ch)
        self.decoder = Decoder(self.encoder.low_level_channels, aspp_ch, n_classes,
                               proj_ch=scaled(48, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4:
            raise ValueError(f"RSSNet expects (B, C, H, W) input, got shape {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % OUTPUT_STRIDE or w % OUTPUT_STRIDE:
            raise ValueError(f"RSSNet input height and width must be divisible by {OUTPUT_STRIDE}, "
                             f"got {h}x{w}")
        low, deep = self.encoder(x)
        logits = self.decoder(low, self.aspp(deep))
        return F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


if __name__ == "__main__":  # python -m model.rssnet [width]: print the parameter count
    import sys

    for w in (float(a) for a in (sys.argv[1:] or ["1.0"])):
        print(f"width {w}: {count_parameters(RSSNet(width=w)):,} parameters")
