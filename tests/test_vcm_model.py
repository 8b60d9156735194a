"""The TimeSformer: shapes, divided space-time attention, embeddings, counted cost."""

from __future__ import annotations

import pytest
import torch
from mlmd_plugins.vcm.model import (
    DividedBlock,
    TimeSformer,
    VcmConfig,
    count_flops,
    count_parameters,
    with_motion,
)
from torch.utils.flop_counter import FlopCounterMode

SMALL = VcmConfig(frames=4, image_size=32, patch=16, dim=32, depth=2, heads=2, dropout=0.0, drop_path=0.0)


def test_default_model_is_a_few_million_parameters_and_gives_logits():
    cfg = VcmConfig()
    model = TimeSformer(cfg).eval()
    assert 1e6 < count_parameters(model) < 6e6
    with torch.inference_mode():
        out = model(torch.randn(2, cfg.frames, 3, cfg.image_size, cfg.image_size))
    assert out.shape == (2, 5)
    assert torch.isfinite(out).all()


def test_temporal_output_projection_starts_at_zero():
    model = TimeSformer(SMALL)
    for block in model.blocks:
        assert torch.count_nonzero(block.temporal_fc.weight) == 0
        assert torch.count_nonzero(block.temporal_fc.bias) == 0


def _strong(block: DividedBlock) -> DividedBlock:
    """Larger weights than the 0.02 init, so that every mixing path shows clearly."""
    for name, m in block.named_modules():
        if isinstance(m, torch.nn.Linear) and not name.endswith("temporal_fc"):
            torch.nn.init.normal_(m.weight, std=0.3)
    return block.eval()


def _frame1_out(block: DividedBlock, x: torch.Tensor, cls: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        _, out = block(cls, x)
    return out[:, 1]


def test_divided_attention_mixes_frames_only_through_temporal_attention():
    torch.manual_seed(0)
    block = _strong(DividedBlock(SMALL, 0.0))
    cls = torch.randn(1, 1, SMALL.dim)
    x = torch.randn(1, 3, 4, SMALL.dim)  # 3 frames of 4 patches
    changed = x.clone()
    changed[:, 0] += torch.randn(1, 4, SMALL.dim)  # alter frame 0 only
    # A fresh block (temporal_fc = 0) is a spatial ViT block: frame 1 ignores frame 0.
    assert torch.allclose(_frame1_out(block, x, cls), _frame1_out(block, changed, cls), atol=1e-6)
    # Once temporal attention has weight, frame 1's patches see frame 0's (eq. 1 over time).
    torch.nn.init.normal_(block.temporal_fc.weight, std=0.2)
    assert not torch.allclose(_frame1_out(block, x, cls), _frame1_out(block, changed, cls), atol=1e-4)


def test_spatial_attention_mixes_patches_of_one_frame():
    torch.manual_seed(1)
    block = _strong(DividedBlock(SMALL, 0.0))
    cls = torch.randn(1, 1, SMALL.dim)
    x = torch.randn(1, 2, 4, SMALL.dim)
    changed = x.clone()
    changed[:, 1, 3] += torch.randn(SMALL.dim)  # patch 3 of frame 1 (not a constant: LayerNorm removes it)
    with torch.no_grad():
        a, b = block(cls, x)[1], block(cls, changed)[1]
    assert not torch.allclose(a[:, 1, 0], b[:, 1, 0], atol=1e-4)  # patch 0 of the same frame moved


def test_embeddings_are_interpolated_for_other_frame_counts_and_sizes():
    model = TimeSformer(SMALL).eval()
    assert model.time_embedding(SMALL.frames) is model.time_embed
    te = model.time_embedding(7)
    assert te.shape == (1, 7, SMALL.dim)
    # linear interpolation keeps the ends near the trained first and last embeddings
    assert torch.allclose(model.time_embedding(SMALL.frames * 2)[0, 0], model.time_embed[0, 0], atol=0.05)
    assert model.space_embedding(3, 5).shape == (1, 16, SMALL.dim)
    with torch.inference_mode():
        out = model(torch.randn(1, 6, 3, 48, 80))
    assert out.shape == (1, 5) and torch.isfinite(out).all()


def test_flop_count_covers_torch_counted_matmuls_and_attention():
    cfg = VcmConfig(frames=4, image_size=64, dim=64, depth=2, heads=2)
    model = TimeSformer(cfg).eval()
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        model(torch.randn(1, cfg.frames, 3, cfg.image_size, cfg.image_size))
    torch_flops = counter.get_total_flops()  # linear, conv and attention products, 2 per MAC
    ours = count_flops(cfg)
    # ours adds softmax, norms, GELU and residuals: a little more, never less
    assert torch_flops <= ours <= 1.15 * torch_flops
    # the attention terms matter: a count without them would fall short of torch's
    assert count_flops(cfg, frames=8) > 2 * ours * 0.95


def test_motion_channels_are_frame_differences_built_inside_the_model():
    cfg = VcmConfig(frames=3, image_size=32, dim=32, depth=1, heads=2, motion="previous", stem="linear")
    model = TimeSformer(cfg).eval()
    assert model.patch_embed.in_channels == 6
    still = torch.randn(1, 1, 3, 32, 32).repeat(1, 3, 1, 1, 1)
    # the difference channels of a still clip are zero: their kernel weights cannot matter
    with torch.no_grad():
        before = model(still)
        model.patch_embed.weight[:, 3:] += 1.0
        assert torch.allclose(before, model(still), atol=1e-5)
        moving = still.clone()
        moving[:, 2] += torch.randn(3, 32, 32)
        assert not torch.allclose(model(moving), before, atol=1e-4)
    plain = VcmConfig(frames=3, image_size=32, dim=32, depth=1, heads=2, motion="none", stem="linear")
    assert count_flops(cfg) > count_flops(plain)


def test_ends_channels_are_differences_to_the_first_and_last_frame():
    video = torch.randn(2, 4, 3, 8, 8)
    x = with_motion(video, "ends")
    assert x.shape == (2, 4, 9, 8, 8)
    assert torch.equal(x[:, :, :3], video)
    assert torch.allclose(x[:, 2, 3:6], video[:, 2] - video[:, 0])  # what has moved so far
    assert torch.allclose(x[:, 1, 6:9], video[:, 1] - video[:, -1])  # what is still to move
    both = with_motion(video, "both")
    assert both.shape[2] == 12 and torch.allclose(both[:, 2, 3:6], video[:, 2] - video[:, 1])
    assert torch.equal(both[:, 0, 3:6], torch.zeros_like(video[:, 0]))  # no frame before the first
    assert torch.equal(both[:, :, 6:], x[:, :, 3:])  # then the ends, as "ends" has them
    assert torch.equal(both[:, :, :3], video)
    assert VcmConfig(motion="both").in_channels == 12


def test_a_config_names_its_motion_kind_and_old_weights_still_load():
    with pytest.raises(ValueError, match="motion must be one of"):
        VcmConfig(motion="sideways")
    assert VcmConfig.from_dict({"motion": True}).motion == "previous"  # weights written before kinds
    assert VcmConfig.from_dict({"motion": False}).motion == "none"


def test_conv_stem_gives_the_same_token_grid_and_is_counted():
    cfg = VcmConfig(frames=2, image_size=64, dim=64, depth=1, heads=2, stem="conv")
    model = TimeSformer(cfg).eval()
    assert model.patch_embed(torch.zeros(2, cfg.in_channels, 64, 64)).shape == (2, 64, 4, 4)
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        model(torch.randn(1, cfg.frames, 3, 64, 64))
    assert counter.get_total_flops() <= count_flops(cfg) <= 1.15 * counter.get_total_flops()


def test_cnn_stem_is_a_wider_conv_stack_to_the_same_grid_and_is_counted():
    cfg = VcmConfig(frames=2, image_size=64, dim=64, depth=1, heads=2, stem="cnn")
    model = TimeSformer(cfg).eval()
    convs = [m for m in model.patch_embed if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32, 64, 64, 64]  # 32-64-64, then the token width
    assert all(c.stride == (2, 2) for c in convs)
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.patch_embed) == 3
    assert model.patch_embed(torch.zeros(2, cfg.in_channels, 64, 64)).shape == (2, 64, 4, 4)
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        model(torch.randn(1, cfg.frames, 3, 64, 64))
    assert counter.get_total_flops() <= count_flops(cfg) <= 1.15 * counter.get_total_flops()
    narrow = VcmConfig(frames=2, image_size=64, dim=64, depth=1, heads=2, stem="conv")
    assert count_flops(cfg) > count_flops(narrow)
    with pytest.raises(ValueError, match="stem must be one of"):
        VcmConfig(stem="resnet")


def test_mean_pool_reads_the_patch_tokens_and_old_configs_keep_the_cls_head():
    assert VcmConfig.from_dict({"stem": "conv", "motion": "both"}).pool == "cls"  # weights before pools
    with pytest.raises(ValueError, match="pool must be one of"):
        VcmConfig(pool="max")
    torch.manual_seed(0)
    cfg = VcmConfig(frames=2, image_size=32, dim=32, depth=1, heads=2, stem="linear", pool="cls+mean")
    model = TimeSformer(cfg).eval()
    video = torch.randn(1, 2, 3, 32, 32)
    with torch.no_grad():
        with_mean = model(video)
        plain = TimeSformer(VcmConfig(**{**cfg.to_dict(), "pool": "cls"})).eval()
        plain.load_state_dict(model.state_dict())  # same parameters: only the pooling differs
        assert not torch.allclose(with_mean, plain(video), atol=1e-4)
    # the loss reaches every patch token's embedding straight from the head
    model.train()
    model(video).sum().backward()
    assert model.pos_embed.grad[0, 1:].abs().sum(dim=1).min() > 0
    assert count_flops(cfg) > count_flops(VcmConfig(**{**cfg.to_dict(), "pool": "cls"}))
