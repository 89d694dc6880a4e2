"""DeepLabv3+ (Chen et al., ECCV 2018) on a MobileNetV2 backbone, for stage 1 (segment): an
RGB camera image (ImageNet mean/std, as ``pipeline.stages.segmenters.preprocess`` makes it)
-> logits of the 19 Cityscapes trainIds at the input size.

- ``MobileNetV2``: the inverted-residual backbone of Sandler et al. 2018 (expand 1x1 + ReLU6,
  depthwise 3x3 + ReLU6, linear 1x1 projection; a residual where shape allows), every channel
  count times ``width`` rounded to a multiple of 8, without the final 1x1 to 1280 channels (as
  DeepLab's MobileNetV2 variant). Output stride 16: the last stride-2 stage (160 channels)
  and the one after it keep stride 1 with dilation 2. ``low`` ends at 1/4 (24 channels at
  width 1, the decoder's skip), ``high`` at 1/16.
- ASPP and the decoder are RSS-Net's (``model.rssnet``, the same paper's design): ASPP with a
  1x1 branch, separable 3x3 branches at rates 6, 12, 18 (those of output stride 16) and image
  pooling, reduced to ``head`` channels; the decoder upsamples that to 1/4, joins a 48-channel
  projection of the 1/4 features (scaled by ``width`` like the head), two separable 3x3 convs,
  a 1x1 to the logits, then bilinear upsampling to the input size.

Any input size works (odd sizes too: stride-2 convs round up, the decoder resizes to the skip's
size). The module is ``torch.jit.script``-able; ``python -m model.deeplab [width ...]`` prints
parameter counts.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.rssnet import ASPP, Decoder, count_parameters, scaled

N_CLASSES = 19                        # Cityscapes trainIds 0..18 (pipeline.classes)
OUTPUT_STRIDE = 16
ASPP_RATES = (6, 12, 18)              # the paper's rates at output stride 16

# (expansion t, channels c at width 1, blocks n, stride s) of MobileNetV2, after its stem.
INVERTED_RESIDUAL_SETTING: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),    # 1/2
    (6, 24, 2, 2),    # 1/4  <- the decoder's low-level features
    (6, 32, 3, 2),    # 1/8
    (6, 64, 4, 2),    # 1/16
    (6, 96, 3, 1),    # 1/16
    (6, 160, 3, 2),   # 1/32 in MobileNetV2; here stride 1, dilation 2 (output stride 16)
    (6, 320, 1, 1),   # dilation 2
)
LOW_LEVEL_SETTING = 2                 # the settings before this index make the 1/4 part


def divisible(channels: float, divisor: int = 8) -> int:
    """MobileNet's rounding: to the nearest multiple of ``divisor``, never below 90 % of it."""
    out = max(divisor, int(channels + divisor / 2) // divisor * divisor)
    return out + divisor if out < 0.9 * channels else out


class ConvBNReLU6(nn.Sequential):
    """k x k convolution (optionally strided, dilated, grouped) + BatchNorm + ReLU6."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, dilation: int = 1,
                 groups: int = 1):
        pad = dilation * (kernel - 1) // 2
        super().__init__(nn.Conv2d(in_ch, out_ch, kernel, stride, pad, dilation=dilation, groups=groups,
                                   bias=False),
                         nn.BatchNorm2d(out_ch), nn.ReLU6(inplace=True))


class InvertedResidual(nn.Module):
    """MobileNetV2's block: 1x1 expansion (t > 1), depthwise 3x3, linear 1x1 projection; the
    input is added back when stride is 1 and the channel count is unchanged."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expansion: int, dilation: int = 1):
        super().__init__()
        hidden = int(round(in_ch * expansion))
        self.use_residual = stride == 1 and in_ch == out_ch
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(ConvBNReLU6(in_ch, hidden, kernel=1))
        layers += [ConvBNReLU6(hidden, hidden, stride=stride, dilation=dilation, groups=hidden),
                   nn.Conv2d(hidden, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch)]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.use_residual:
            return x + self.conv(x)
        return self.conv(x)


class MobileNetV2(nn.Module):
    """The backbone at output stride 16: ``forward`` returns (1/4 features, 1/16 features)."""

    def __init__(self, width: float = 1.0, in_ch: int = 3):
        super().__init__()
        ch = divisible(32 * width)
        low: list[nn.Module] = [ConvBNReLU6(in_ch, ch, stride=2)]
        high: list[nn.Module] = []
        stride_so_far, dilation = 2, 1
        for i, (t, c, n, s) in enumerate(INVERTED_RESIDUAL_SETTING):
            out = divisible(c * width)
            if stride_so_far * s > OUTPUT_STRIDE:     # past OS 16: dilate instead of striding
                dilation, s = dilation * s, 1
            stride_so_far *= s
            for j in range(n):
                block = InvertedResidual(ch, out, s if j == 0 else 1, t, dilation)
                (low if i < LOW_LEVEL_SETTING else high).append(block)
                ch = out
            if i == LOW_LEVEL_SETTING - 1:
                self.low_level_channels = ch
        self.low = nn.Sequential(*low)
        self.high = nn.Sequential(*high)
        self.out_channels = ch

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = self.low(x)
        return low, self.high(low)


class DeepLabV3Plus(nn.Module):
    """(B, 3, H, W) normalised RGB -> (B, ``n_classes``, H, W) logits.

    ``width`` scales the backbone (MobileNetV2's multiplier) and the head (ASPP and decoder:
    256 and 48 channels at width 1)."""

    def __init__(self, width: float = 1.0, n_classes: int = N_CLASSES, in_ch: int = 3):
        super().__init__()
        if width <= 0:
            raise ValueError(f"width must be > 0, got {width}")
        self.width = width
        self.backbone = MobileNetV2(width, in_ch)
        head = scaled(256, width)
        self.aspp = ASPP(self.backbone.out_channels, head, rates=ASPP_RATES)
        self.decoder = Decoder(self.backbone.low_level_channels, head, n_classes, proj_ch=scaled(48, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4:
            raise ValueError(f"DeepLabV3Plus expects (B, 3, H, W) input, got {x.ndim} dimensions")
        low, deep = self.backbone(x)
        logits = self.decoder(low, self.aspp(deep))
        return F.interpolate(logits, size=(x.shape[-2], x.shape[-1]), mode="bilinear", align_corners=False)


def parameter_count(width: float = 1.0) -> int:
    """Trainable parameters of ``DeepLabV3Plus(width)``."""
    return count_parameters(DeepLabV3Plus(width=width))


if __name__ == "__main__":  # python -m model.deeplab [width ...]: parameter counts
    import sys

    for w in (float(a) for a in (sys.argv[1:] or ["1.0", "0.5"])):
        print(f"width {w}: {parameter_count(w):,} parameters")
