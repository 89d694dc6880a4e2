"""RSS-Net structure: parameter count, output size, output stride 16, separable convs only."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.rssnet import ASPP, RSSNet, SeparableConv, count_parameters


def test_parameter_count_at_paper_width():
    n = count_parameters(RSSNet(width=1.0))
    print(f"RSS-Net width 1.0: {n:,} parameters")
    assert 6_000_000 <= n <= 10_000_000
    assert count_parameters(RSSNet(width=0.25)) < n / 8      # the multiplier shrinks it ~quadratically


@pytest.mark.parametrize("shape", [(2, 3, 64, 64), (1, 3, 32, 48)])
def test_output_has_input_size_and_seven_classes(shape):
    torch.manual_seed(0)
    model = RSSNet(width=0.125).eval()
    with torch.no_grad():
        out = model(torch.rand(shape))
    assert out.shape == (shape[0], 7, shape[2], shape[3])
    assert torch.isfinite(out).all()


def test_smallest_feature_map_is_one_sixteenth():
    model = RSSNet(width=0.125).eval()
    sizes = []
    hooks = [m.register_forward_hook(lambda m, i, o: sizes.append(tuple(o.shape[-2:])))
             for m in model.modules() if isinstance(m, (nn.Conv2d, nn.MaxPool2d))]
    with torch.no_grad():
        model(torch.rand(1, 3, 64, 96))
    for h in hooks:
        h.remove()
    # Global pooling's 1x1 map is the image-level branch of ASPP, not a feature map of the image.
    spatial = {s for s in sizes if s != (1, 1)}
    assert min(spatial) == (4, 6)
    assert sum(isinstance(m, nn.MaxPool2d) for m in model.modules()) == 1  # one pool module...
    pools = []
    model.encoder.pool.register_forward_hook(lambda m, i, o: pools.append(o.shape[-2:]))
    with torch.no_grad():
        model(torch.rand(1, 3, 64, 96))
    assert len(pools) == 4                                                 # ...applied exactly 4 times


def test_every_spatial_conv_is_depthwise_and_followed_by_pointwise():
    model = RSSNet(width=0.25)
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d)]
    assert len(convs) > 20
    order = list(model.modules())
    n_spatial = 0
    for i, conv in enumerate(convs):
        if conv.kernel_size != (1, 1):
            n_spatial += 1
            assert conv.groups == conv.in_channels == conv.out_channels, conv
            following = convs[i + 1]
            assert following.kernel_size == (1, 1) and following.in_channels == conv.out_channels
            # ...and the pointwise conv is the next conv run after it (same SeparableConv).
            parent = next(m for m in order if isinstance(m, SeparableConv) and conv in list(m.modules()))
            assert following in list(parent.modules())
    assert n_spatial >= 10
    dilations = {c.dilation for c in convs if c.kernel_size != (1, 1)}
    assert (2, 2) in dilations and {(6, 6), (12, 12), (18, 18)} <= dilations


def test_aspp_and_decoder_channels_at_width_one():
    model = RSSNet(width=1.0)
    assert isinstance(model.aspp, ASPP)
    assert model.aspp.project[0].out_channels == 256
    assert model.decoder.project_low[0].out_channels == 48
    assert model.decoder.fuse[0][0].in_channels == 304


@pytest.mark.parametrize("shape", [(1, 3, 40, 64), (1, 3, 64, 24)])
def test_sizes_not_divisible_by_16_are_a_clear_error(shape):
    with pytest.raises(ValueError, match="divisible by 16"):
        RSSNet(width=0.125)(torch.rand(shape))
