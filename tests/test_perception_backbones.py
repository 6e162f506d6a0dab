"""Encoders: DINOv3 adapter on a tiny random config loaded offline; CNN encoder; errors."""

from __future__ import annotations

import json

import pytest
import torch

from perception.backbones import CNNEncoder, DINOv3Encoder, Encoder
from perception.errors import InvalidConfig, InvalidShape, WeightsNotFound


@pytest.fixture(scope="module")
def tiny_dinov3(tmp_path_factory):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    cfg = DINOv3ViTConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        patch_size=8,
        image_size=64,
        num_register_tokens=4,
    )
    torch.manual_seed(0)
    model = DINOv3ViTModel(cfg).eval()
    path = tmp_path_factory.mktemp("dinov3")
    model.save_pretrained(path)
    return path, model


def test_dinov3_adapter_offline(tiny_dinov3, monkeypatch):
    path, reference = tiny_dinov3
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    enc = DINOv3Encoder(path, input_size=48)
    assert isinstance(enc, Encoder)
    assert enc.grid == (6, 6) and enc.embed_dim == 32 and enc.frozen
    assert all(not p.requires_grad for p in enc.parameters())
    images = torch.rand(2, 3, 60, 90)  # any size: resized inside
    tokens = enc.encode(images)
    assert tokens.shape == (2, 36, 32)
    # equals the reference model's patch tokens (CLS + 4 registers stripped) after resize + norm
    x = torch.nn.functional.interpolate(images, size=(48, 48), mode="bilinear", align_corners=False)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        hidden = reference(pixel_values=(x - mean) / std).last_hidden_state
    assert hidden.shape[1] == 1 + 4 + 36
    torch.testing.assert_close(tokens, hidden[:, 5:], atol=1e-5, rtol=1e-5)
    enc.train()
    assert not enc.model.training


def test_dinov3_missing_or_wrong_path(tmp_path):
    with pytest.raises(WeightsNotFound, match="config.json"):
        DINOv3Encoder(tmp_path / "nowhere")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "dinov3_vit"}))
    with pytest.raises(WeightsNotFound, match=r"model\.safetensors"):
        DINOv3Encoder(tmp_path)


def test_dinov3_wrong_model_type(tmp_path):
    from transformers import BertConfig

    BertConfig(
        hidden_size=8, num_hidden_layers=1, num_attention_heads=2, intermediate_size=8
    ).save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(WeightsNotFound, match="dinov3_vit"):
        DINOv3Encoder(tmp_path)


def test_dinov3_input_size_must_divide(tiny_dinov3):
    with pytest.raises(InvalidConfig, match="patch size 8"):
        DINOv3Encoder(tiny_dinov3[0], input_size=50)


def test_cnn_encoder_shapes_and_gradients():
    enc = CNNEncoder(input_size=64, embed_dim=24, depth=3, width=8)
    assert isinstance(enc, Encoder) and enc.grid == (8, 8) and not enc.frozen
    tokens = enc.encode(torch.rand(2, 3, 64, 64))
    assert tokens.shape == (2, 64, 24)
    tokens.sum().backward()
    assert all(p.grad is not None for p in enc.parameters())
    with pytest.raises(InvalidShape, match=r"\(B, 3, H, W\)"):
        enc.encode(torch.rand(2, 1, 64, 64))
    with pytest.raises(InvalidShape, match="float"):
        enc.encode(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(InvalidConfig, match="multiple of 2\\*\\*depth"):
        CNNEncoder(input_size=60, depth=3)
