"""DINOv2 weight loading: real transformers files and facebookresearch-format .pth, parity with transformers."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from wamcore.nn.dinov2 import IMAGENET_MEAN, IMAGENET_STD, build_dinov2
from wamcore.nn.dinov2_weights import (
    FB_FORMAT,
    HF_FORMAT,
    DinoV2WeightsError,
    diff_state_dict,
    load_dinov2_weights,
    read_dinov2_checkpoint,
    spec_from_checkpoint,
)

transformers = pytest.importorskip("transformers")

TINY = dict(embed_dim=64, depth=2, num_heads=4, pretrain_img_size=224)  # 16 x 16 pos-embed grid


def _images(n: int = 2, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, 224, 448, generator=g)  # (N, 3, H, W) in [0, 1]
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def _hf_model(registers: int = 0):
    kw = dict(
        hidden_size=64, num_hidden_layers=2, num_attention_heads=4, patch_size=14, image_size=224,
        layerscale_value=0.5,
    )
    torch.manual_seed(0)
    if registers:
        cfg = transformers.Dinov2WithRegistersConfig(num_register_tokens=registers, **kw)
        model = transformers.Dinov2WithRegistersModel(cfg)
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**kw))
    with torch.no_grad():  # non-trivial values everywhere (HF inits tokens/pos-embeds small or zero)
        for name, p in model.named_parameters():
            if "embeddings" in name or "lambda1" in name or "norm" in name:
                p.add_(0.1 * torch.randn_like(p))
    return model.eval()


@pytest.mark.slow
@pytest.mark.parametrize("registers", [0, 4])
def test_huggingface_safetensors_matches_transformers(tmp_path, registers):
    hf = _hf_model(registers)
    hf.save_pretrained(tmp_path, safe_serialization=True)  # the real hub layout: model.safetensors + config.json
    path = tmp_path / "model.safetensors"
    ours = build_dinov2("vitb14_reg4" if registers else "vitb14", **TINY).eval()
    ckpt = load_dinov2_weights(ours, path)
    assert ckpt.source_format == HF_FORMAT
    assert ours.spec.interpolate_offset == 0.0  # transformers interpolates by size
    x = _images()
    with torch.no_grad():
        ref = hf(pixel_values=x).last_hidden_state  # (N, 1 + R + 512, 64)
        got = ours.forward_tokens(x)
    assert got.shape == ref.shape == (2, 1 + registers + 512, 64)
    assert (got - ref).abs().max().item() < 1e-4
    # The facebookresearch convention on the same weights differs measurably (offset 0.1): the switch matters.
    if not registers:
        ours.spec = dataclasses.replace(ours.spec, interpolate_offset=0.1)
        with torch.no_grad():
            assert (ours.forward_tokens(x) - ref).abs().max().item() > 1e-4
    # The architecture can be read back from the file alone.
    spec = spec_from_checkpoint(ckpt, num_heads=4)
    assert (spec.embed_dim, spec.depth, spec.pretrain_img_size, spec.num_register_tokens) == (64, 2, 224, registers)


def test_facebookresearch_pth_round_trip_with_chunked_blocks(tmp_path):
    src = build_dinov2("vitb14", **TINY)
    with torch.no_grad():
        for p in src.parameters():
            p.add_(0.05 * torch.randn_like(p))
    sd = src.state_dict()
    plain = tmp_path / "dinov2_vitb14_pretrain.pth"
    torch.save(sd, plain)
    # A training checkpoint: wrapped, prefixed, blocks nested as blocks.{chunk}.{i} with global indices.
    chunked = {f"backbone.{k.replace('blocks.1.', 'blocks.1.1.').replace('blocks.0.', 'blocks.0.0.')}": v
               for k, v in sd.items()}
    wrapped = tmp_path / "training_checkpoint.pth"
    torch.save({"teacher": chunked, "iteration": torch.tensor(7)}, wrapped)
    x = _images(1)
    with torch.no_grad():
        ref = src.eval().forward_tokens(x)
    for path in (plain, wrapped):
        dst = build_dinov2("vitb14", **TINY).eval()
        ckpt = load_dinov2_weights(dst, path)
        assert ckpt.source_format == FB_FORMAT
        assert (dst.spec.interpolate_offset, dst.spec.interpolate_antialias) == (0.1, False)  # hub default kept
        with torch.no_grad():
            assert torch.equal(dst.forward_tokens(x), ref)


def test_mismatches_are_named(tmp_path):
    hf = _hf_model()
    hf.save_pretrained(tmp_path, safe_serialization=True)
    path = tmp_path / "model.safetensors"
    deeper = build_dinov2("vitb14", **{**TINY, "depth": 3})
    with pytest.raises(DinoV2WeightsError, match=r"1[0-9] missing: blocks\.2\.") as err:
        load_dinov2_weights(deeper, path)
    assert "blocks.2.attn.qkv.weight" in err.value.mismatch.missing
    wrong_grid = build_dinov2("vitb14", **{**TINY, "pretrain_img_size": 518})
    with pytest.raises(DinoV2WeightsError, match=r"pos_embed expected \[1, 1370, 64\] got \[1, 257, 64\]"):
        load_dinov2_weights(wrong_grid, path)
    shallower = build_dinov2("vitb14", **{**TINY, "depth": 1})
    with pytest.raises(DinoV2WeightsError, match=r"unexpected: blocks\.1\."):
        load_dinov2_weights(shallower, path)
    bogus = tmp_path / "other.pth"
    torch.save({"encoder.weight": torch.zeros(3)}, bogus)
    with pytest.raises(DinoV2WeightsError, match="not a DINOv2 checkpoint"):
        read_dinov2_checkpoint(bogus)
    with pytest.raises(DinoV2WeightsError, match="no such file"):
        read_dinov2_checkpoint(tmp_path / "absent.pth")


def test_paper_backbone_has_the_official_tensor_names_and_shapes():
    # dinov2_vitb14_pretrain.pth: cls_token (1,1,768), pos_embed (1,1370,768), mask_token (1,768), 12 blocks.
    official = {"cls_token": (1, 1, 768), "pos_embed": (1, 1370, 768), "mask_token": (1, 768),
                "patch_embed.proj.weight": (768, 3, 14, 14), "patch_embed.proj.bias": (768,),
                "norm.weight": (768,), "norm.bias": (768,)}
    per_block = {"norm1.weight": (768,), "norm1.bias": (768,), "attn.qkv.weight": (2304, 768), "attn.qkv.bias": (2304,),
                 "attn.proj.weight": (768, 768), "attn.proj.bias": (768,), "ls1.gamma": (768,), "norm2.weight": (768,),
                 "norm2.bias": (768,), "mlp.fc1.weight": (3072, 768), "mlp.fc1.bias": (3072,),
                 "mlp.fc2.weight": (768, 3072), "mlp.fc2.bias": (768,), "ls2.gamma": (768,)}
    official.update({f"blocks.{i}.{k}": s for i in range(12) for k, s in per_block.items()})
    with torch.device("meta"):
        model = build_dinov2("vitb14")
    assert not diff_state_dict(model.state_dict(), {k: torch.empty(s, device="meta") for k, s in official.items()})
    assert (model.spec.interpolate_offset, model.spec.interpolate_antialias) == (0.1, False)
