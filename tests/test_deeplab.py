"""model/deeplab.py: DeepLabv3+ on MobileNetV2 (output stride 16), 19 Cityscapes trainIds,
TorchScript-able with the same outputs."""

from __future__ import annotations

import pytest
import torch

from model.deeplab import N_CLASSES, OUTPUT_STRIDE, DeepLabV3Plus, MobileNetV2, divisible, parameter_count


@pytest.fixture(scope="module")
def net() -> DeepLabV3Plus:
    torch.manual_seed(0)
    return DeepLabV3Plus(width=0.35).eval()


@pytest.mark.parametrize("size", [(64, 80), (50, 70)])
def test_logits_have_19_channels_at_the_input_size(net, size):
    with torch.inference_mode():
        out = net(torch.randn(2, 3, *size))
    assert out.shape == (2, N_CLASSES, *size) and N_CLASSES == 19
    assert torch.isfinite(out).all()


def test_backbone_is_output_stride_16_with_a_quarter_size_skip():
    bb = MobileNetV2(width=0.5).eval()
    with torch.inference_mode():
        low, deep = bb(torch.randn(1, 3, 96, 128))
    assert low.shape[-2:] == (96 // 4, 128 // 4) and low.shape[1] == bb.low_level_channels == divisible(24 * 0.5)
    assert deep.shape[-2:] == (96 // OUTPUT_STRIDE, 128 // OUTPUT_STRIDE) and deep.shape[1] == divisible(320 * 0.5)
    dilated = [m for m in bb.high.modules() if isinstance(m, torch.nn.Conv2d) and m.dilation != (1, 1)]
    assert dilated and all(m.stride == (1, 1) for m in dilated)      # the last stages dilate instead of striding


def test_scripted_equals_eager(net, tmp_path):
    scripted = torch.jit.script(net)
    path = tmp_path / "m.ts"
    torch.jit.save(scripted, str(path))
    loaded = torch.jit.load(str(path))
    x = torch.randn(1, 3, 48, 64)
    with torch.inference_mode():
        ref = net(x)
        assert torch.allclose(loaded(x), ref, atol=1e-5, rtol=1e-4)
        assert torch.allclose(scripted(x), ref, atol=1e-5, rtol=1e-4)


def test_width_scales_the_parameter_count():
    small, chosen = parameter_count(0.35), parameter_count(0.5)
    assert 200_000 < small < chosen < 1_000_000 < parameter_count(1.0)
    with pytest.raises(ValueError, match="width"):
        DeepLabV3Plus(width=0)
