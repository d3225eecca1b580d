"""The U-Net: presets, config round trips, block maths, attention modes, time handling."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torch.nn import functional as F

from matview.diffusion.network import (
    PRESETS,
    SelfAttention,
    UNet,
    UNetConfig,
    Upsample,
    count_parameters,
    timestep_embedding,
)

SMALL = UNetConfig(
    widths=(8, 16, 16), attention_levels=(1,), attention_heads=2, norm_groups=4,
    time_channels=8, time_embed_dim=16, mid_activation=None,
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_paper_preset_has_the_papers_parameter_count():
    with torch.device("meta"):
        flash = UNet(PRESETS["paper"].replace(in_channels=16))
        unconditional = UNet(PRESETS["paper"])
    assert count_parameters(flash) == 256_069_770
    assert count_parameters(unconditional) == 256_062_858  # only conv_in differs (DESIGN §5)


def test_paper_preset_matches_design():
    config = PRESETS["paper"]
    assert config.widths == (128, 256, 512, 512, 1024, 1024)
    assert (config.blocks_down, config.blocks_up, config.block) == (2, 3, "convnext")
    assert config.attention_levels == (3, 4) and config.mid_attention
    assert (config.time_channels, config.time_embed_dim, config.norm_groups) == (128, 512, 32)
    with torch.device("meta"):
        net = UNet(config)
    # attention after every block at levels 3 and 4 (32² and 16² at 256²), none elsewhere
    assert [len(level.attentions) for level in net.down] == [0, 0, 0, 2, 2, 0]
    assert [len(level.attentions) for level in net.up] == [0, 0, 0, 3, 3, 0]
    assert net.down[3].attentions[0].heads == 8


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_round_trips_through_json(name):
    config = PRESETS[name]
    data = json.loads(json.dumps(config.to_dict()))
    assert UNetConfig.from_dict(data) == config


def test_from_dict_rejects_unknown_keys():
    data = SMALL.to_dict() | {"heads": 4}
    with pytest.raises(ValueError, match="unknown UNetConfig keys \\['heads'\\]"):
        UNetConfig.from_dict(data)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"blocks_up": 2}, "blocks_up == blocks_down \\+ 1"),
        ({"attention_levels": (5,)}, "out of range"),
        ({"attention_heads": 3}, "cannot be split into heads"),
        ({"attention_head_dim": 4}, "exactly one of"),
        ({"block": "transformer"}, "block must be one of"),
        ({"activation": "tanh"}, "activation must be one of"),
        ({"downsample_padding": 2}, "downsample_padding"),
    ],
)
def test_config_rejects_inconsistent_values(changes, message):
    with pytest.raises(ValueError, match=message):
        SMALL.replace(**changes)


def test_norm_groups_that_do_not_divide_are_named():
    with pytest.raises(ValueError, match="norm_groups=3 does not divide"):
        UNet(SMALL.replace(norm_groups=3))


@pytest.mark.parametrize("block", ["convnext", "resnet"])
def test_forward_shape_and_training_gradients(block):
    net = UNet(SMALL.replace(block=block, in_channels=13))
    x = torch.randn(2, 13, 32, 32)
    out = net(x, torch.tensor([10.0, 900.0]))
    assert out.shape == (2, 10, 32, 32) and out.is_contiguous()
    out.square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


def test_no_grad_forward_equals_grad_forward():
    # the no-grad path uses in-place activations; it must compute the same function
    net = UNet(SMALL)
    x, t = torch.randn(1, 10, 16, 16), torch.tensor([321.0])
    with torch.no_grad():
        a = net(x, t)
    b = net(x, t).detach()
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_scalar_timestep_broadcasts_and_layout_does_not_matter():
    net = UNet(SMALL).eval()
    x = torch.randn(3, 10, 16, 16)
    with torch.no_grad():
        batched = net(x, torch.full((3,), 250.0))
        scalar = net(x, 250.0)
        int_steps = net(x, torch.full((3,), 250))
        channels_last = net(x.contiguous(memory_format=torch.channels_last), 250.0)
    torch.testing.assert_close(scalar, batched, rtol=0, atol=0)
    torch.testing.assert_close(int_steps, batched, rtol=0, atol=0)
    torch.testing.assert_close(channels_last, batched, rtol=0, atol=1e-6)


def test_timestep_scale_is_applied_before_the_embedding():
    compat = UNet(SMALL.replace(timestep_scale=1e-3)).eval()
    plain = UNet(SMALL).eval()
    plain.load_state_dict(compat.state_dict())
    x = torch.randn(1, 10, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(compat(x, 500.0), plain(x, 0.5), rtol=0, atol=0)
        assert not torch.allclose(compat(x, 500.0), plain(x, 500.0))


def test_timestep_embedding_is_sin_then_cos_of_geometric_frequencies():
    t = torch.tensor([0.0, 1.0, 37.5])
    emb = timestep_embedding(t, 8, 10000.0)
    freqs = torch.tensor([10000.0 ** (-k / 4) for k in range(4)])
    torch.testing.assert_close(emb[:, :4], torch.sin(t[:, None] * freqs))
    torch.testing.assert_close(emb[:, 4:], torch.cos(t[:, None] * freqs))
    assert emb[1, 0] == pytest.approx(math.sin(1.0))


def test_bad_inputs_are_rejected():
    net = UNet(SMALL)
    with pytest.raises(ValueError, match=r"expected input \(B, 10, H, W\)"):
        net(torch.randn(1, 9, 16, 16), 1.0)
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.randn(1, 10, 18, 16), 1.0)
    with pytest.raises(ValueError, match="timesteps"):
        net(torch.randn(2, 10, 16, 16), torch.ones(3))


def test_upsample_equals_nearest_then_conv():
    up = Upsample(6)
    for shape in ((2, 6, 5, 7), (1, 6, 1, 1)):
        x = torch.randn(*shape, requires_grad=True)
        fast = up(x)
        reference = up.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))
        torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-5)
        assert fast.is_contiguous(memory_format=torch.channels_last)
        # same gradients for the input and the 3×3 weights (training uses the fast path)
        for g_fast, g_ref in zip(torch.autograd.grad(fast.square().sum(), [x, up.conv.weight]),
                                 torch.autograd.grad(reference.square().sum(), [x, up.conv.weight])):
            torch.testing.assert_close(g_fast, g_ref, rtol=1e-4, atol=1e-4)


def test_upsample_kernel_cache_follows_weight_updates():
    up = Upsample(4)
    x = torch.randn(1, 4, 3, 3)
    with torch.no_grad():
        up(x)
        up.conv.weight.mul_(-2.0)
        up.conv.bias.add_(1.0)
        torch.testing.assert_close(up(x), up.conv(F.interpolate(x, scale_factor=2.0)), rtol=1e-5, atol=1e-5)


def _attention(swapped: bool) -> SelfAttention:
    return SelfAttention(16, SMALL.replace(attention_heads=None, attention_head_dim=4,
                                           compat_swapped_heads=swapped)).eval()


def test_swapped_heads_attend_within_each_pixel_only():
    spatial, swapped = _attention(False), _attention(True)
    swapped.load_state_dict(spatial.state_dict())
    x = torch.randn(1, 16, 6, 6)
    # Exchange some channels between pixels (0, 0) and (5, 5): every other pixel is unchanged
    # and so are the GroupNorm statistics (same values, same sums of squares).
    edited = x.clone()
    edited[0, ::3, 0, 0], edited[0, ::3, 5, 5] = x[0, ::3, 5, 5], x[0, ::3, 0, 0]
    with torch.no_grad():
        d_swapped = (swapped(edited) - swapped(x)).abs().amax(1)[0]
        d_spatial = (spatial(edited) - spatial(x)).abs().amax(1)[0]
    others = torch.ones(6, 6, dtype=torch.bool)
    others[0, 0] = others[5, 5] = False
    assert d_swapped[0, 0] > 1e-3 and d_swapped[others].max() < 1e-6
    assert d_spatial[others].min() > 1e-6


def test_swapped_heads_match_an_explicit_per_pixel_softmax():
    attention = _attention(True)
    x = torch.randn(2, 16, 4, 4)
    with torch.no_grad():
        out = attention(x)
        tokens = F.group_norm(x, 4, attention.norm.weight, attention.norm.bias, 1e-5)
        tokens = tokens.permute(0, 2, 3, 1).reshape(2, 16, 16)  # (B, pixels, C)
        q, k, v = (p(tokens).view(2, 16, 4, 4) for p in (attention.to_q, attention.to_k, attention.to_v))
        # per pixel: 4 groups of 4 channels are the tokens; scores scaled by 1/d
        scores = torch.einsum("bpid,bpjd->bpij", q, k) / 4.0
        mixed = torch.einsum("bpij,bpjd->bpid", scores.softmax(-1), v).reshape(2, 16, 16)
        expected = attention.to_out(mixed).view(2, 4, 4, 16).permute(0, 3, 1, 2) + x
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_spatial_attention_matches_explicit_multihead_attention():
    attention = _attention(False)
    x = torch.randn(1, 16, 3, 5)
    with torch.no_grad():
        out = attention(x)
        tokens = F.group_norm(x, 4, attention.norm.weight, attention.norm.bias, 1e-5)
        tokens = tokens.permute(0, 2, 3, 1).reshape(1, 15, 16)
        q, k, v = (p(tokens).view(1, 15, 4, 4).transpose(1, 2) for p in (attention.to_q, attention.to_k, attention.to_v))
        weights = (q @ k.transpose(-1, -2) / 2.0).softmax(-1)  # 1/sqrt(d), d = 4
        mixed = (weights @ v).transpose(1, 2).reshape(1, 15, 16)
        expected = attention.to_out(mixed).view(1, 3, 5, 16).permute(0, 3, 1, 2) + x
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_convnext_block_follows_design():
    net = UNet(SMALL)
    block = net.down[1].blocks[0]  # 8 -> 16 channels, has a 1x1 shortcut
    x, temb = torch.randn(2, 8, 8, 8), torch.randn(2, 16)
    with torch.no_grad():
        h = block.depthwise(x) + block.time_proj(temb)[:, :, None, None]
        h = F.group_norm(h, 4, block.norm.weight, block.norm.bias, 1e-5)
        h = block.project(F.silu(block.expand(h)))
        expected = h + block.shortcut(x)
        torch.testing.assert_close(block(x, temb), expected, rtol=1e-5, atol=1e-5)
    assert block.expand.out_channels == 4 * 16 and block.depthwise.groups == 8
