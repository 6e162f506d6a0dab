"""The fast evaluation orders in perception.model equal the straightforward formulas.

Each reference below is the plain formula the component's docstring states, written with
the component's own parameters (nn.MultiheadAttention, an explicit softmax, the FiLM-ed
tensor G~ fed to the conv head, the 2D Gaussian). Outputs and parameter gradients must
agree, so checkpoints and training runs see the same function either way.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from perception.checkpoint import SHIPPED_CHECKPOINT, load_model
from perception.config import SurgLATConfig
from perception.model import SurgLATHeads
from perception.model.attention import (
    CrossAttention,
    FewQueryCrossAttention,
    SelfAttentionLayer,
    StateToTokenAttention,
)
from perception.model.decoder import StateConditionedDecoder
from perception.model.prior import MemoryPrior, gaussian_grid

C = 16
TOL = dict(atol=1e-5, rtol=1e-5)  # outputs
GRAD_TOL = dict(atol=1e-4, rtol=1e-4)  # gradients: longer chains of float32 round-off


def _randomise(module: nn.Module, seed: int) -> nn.Module:
    """Give every parameter a non-trivial value (FiLM and biases start at zero)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return module


def _grads(module: nn.Module, inputs: tuple[torch.Tensor, ...], out: torch.Tensor):
    """Gradients of a fixed random projection of `out` w.r.t. parameters and inputs."""
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(99))
    params = [p for p in module.parameters() if p.requires_grad]
    return torch.autograd.grad((out * w).sum(), params + list(inputs), allow_unused=True)


def _assert_same_function(module, fast, ref, inputs):
    inputs = tuple(x.clone().requires_grad_(True) for x in inputs)
    out_fast, out_ref = fast(*inputs), ref(*inputs)
    torch.testing.assert_close(out_fast, out_ref, **TOL)
    for g_fast, g_ref in zip(
        _grads(module, inputs, out_fast), _grads(module, inputs, out_ref), strict=True
    ):
        if g_ref is None:
            assert g_fast is None or float(g_fast.abs().max()) == 0.0
        else:
            torch.testing.assert_close(g_fast, g_ref, **GRAD_TOL)


# ---- references: the formulas as written ---------------------------------------------------


def ref_cross_attention(m: CrossAttention, query, context):
    kv = m.norm_kv(context)
    return m.attn(m.norm_q(query), kv, kv, need_weights=False)[0]


def ref_softmax_attention(q, k, v):
    """softmax(q k^T / sqrt(d)) v for (B, heads, N, d) tensors."""
    return torch.softmax(q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5, dim=-1) @ v


def ref_self_attention_layer(m: SelfAttentionLayer, x):
    b, n, c = x.shape
    nh = m.num_heads
    q, k, v = m.qkv(m.norm(x)).chunk(3, dim=-1)
    heads = [t.view(b, n, nh, c // nh).transpose(1, 2) for t in (q, k, v)]
    x = x + m.proj(ref_softmax_attention(*heads).transpose(1, 2).reshape(b, n, c))
    return x + m.ffn(x)


def ref_state_to_token(m: StateToTokenAttention, query, state):
    b, n, c = query.shape
    nh = m.num_heads
    kv = m.norm_kv(state)
    q = m.q(m.norm_q(query)).view(b, n, nh, -1).transpose(1, 2)
    k = m.k(kv).view(b, -1, nh, c // nh).transpose(1, 2)
    v = m.v(kv).view(b, -1, nh, c // nh).transpose(1, 2)
    return m.o(ref_softmax_attention(q, k, v).transpose(1, 2).reshape(b, n, c))


def ref_decoder(d: StateConditionedDecoder, f_refined, z):
    """G = F' + CrossAttn(F', Z); G~ = G (1 + g) + b; U = ConvHead(G~); H = Logit(U); ..."""
    b, _, c = f_refined.shape
    h, w = d.grid
    g = f_refined + ref_state_to_token(d.state_to_token, f_refined, z)
    gain, bias = d.film(z.mean(1)).chunk(2, dim=-1)
    g = g * (1.0 + gain.unsqueeze(1)) + bias.unsqueeze(1)
    grid = g.transpose(1, 2).reshape(b, c, h, w)
    if (h, w) != (d.heatmap_size, d.heatmap_size):
        grid = F.interpolate(grid, size=(d.heatmap_size,) * 2, mode="bilinear")
    feat = d.conv(grid)
    heatmap = d.logit(feat).squeeze(1)
    pooled = (torch.softmax(heatmap.flatten(1), -1).unsqueeze(1) * feat.flatten(2)).sum(-1)
    head_in = torch.cat([z.mean(1), pooled], dim=-1)
    reg = torch.sigmoid(d.reg_head(head_in)) if d.reg_head is not None else None
    return heatmap, d.scale_head(head_in), reg


def ref_gaussian_grid(center, grid, sigma):
    h, w = grid
    ys = (torch.arange(h, dtype=center.dtype) + 0.5) / h
    xs = (torch.arange(w, dtype=center.dtype) + 0.5) / w
    d2 = (xs.view(1, 1, w) - center[:, 0].view(-1, 1, 1)) ** 2 + (
        ys.view(1, h, 1) - center[:, 1].view(-1, 1, 1)
    ) ** 2
    return torch.exp(-d2 / (2.0 * sigma**2)).reshape(center.shape[0], h * w)


# ---- tests ----------------------------------------------------------------------------------


@pytest.mark.parametrize("m_tokens, n_tokens", [(3, 7), (4, 64), (1, 1)])
def test_cross_attention_equals_multihead_attention(m_tokens, n_tokens):
    torch.manual_seed(0)
    m = _randomise(CrossAttention(C, 4), 1)
    q, ctx = torch.randn(2, m_tokens, C), torch.randn(2, n_tokens, C)
    _assert_same_function(m, m, lambda a, b: ref_cross_attention(m, a, b), (q, ctx))


def test_cross_attention_dropout_matches_multihead_attention_in_training():
    m = _randomise(CrossAttention(C, 4, dropout=0.3), 2).train()
    q, ctx = torch.randn(2, 5, C), torch.randn(2, 9, C)
    torch.manual_seed(7)
    fast = m(q, ctx)
    torch.manual_seed(7)
    ref = ref_cross_attention(m, q, ctx)
    torch.testing.assert_close(fast, ref, **TOL)


def test_few_query_cross_attention_equals_multihead_attention():
    torch.manual_seed(0)
    m = _randomise(FewQueryCrossAttention(C, 4), 3)
    q, ctx = torch.randn(2, 5, C), torch.randn(2, 50, C)
    _assert_same_function(m, m, lambda a, b: ref_cross_attention(m, a, b), (q, ctx))


def test_self_attention_layer_equals_explicit_softmax_attention():
    torch.manual_seed(0)
    m = _randomise(SelfAttentionLayer(C, 4, 2, 0.0), 4)
    x = torch.randn(2, 30, C)
    _assert_same_function(m, m, lambda a: ref_self_attention_layer(m, a), (x,))


def test_state_to_token_attention_and_its_factors():
    torch.manual_seed(0)
    m = _randomise(StateToTokenAttention(C, 4), 5)
    f, z = torch.randn(2, 40, C), torch.randn(2, 3, C)
    _assert_same_function(m, m, lambda a, b: ref_state_to_token(m, a, b), (f, z))
    attn, values = m.factors(f, z)
    assert attn.shape == (2, 4 * 3, 40) and values.shape == (2, 4 * 3, C)
    # each head's weights over the K state tokens sum to one for every query token
    torch.testing.assert_close(attn.view(2, 4, 3, 40).sum(2), torch.ones(2, 4, 40))


@pytest.mark.parametrize("heatmap_size", [8, 4, 16])
@pytest.mark.parametrize("regression", [False, True])
def test_decoder_fold_equals_film_then_conv_head(heatmap_size, regression):
    """heatmap_size == grid, downsampled and upsampled (interpolation after the 1x1 conv).

    Width 64 gives mid = 16 channels in 8 GroupNorm groups: with one channel per group the
    norm would cancel any per-channel constant, hiding an error in the folded bias.
    """
    torch.manual_seed(0)
    width = 64
    d = _randomise(StateConditionedDecoder(width, 4, (8, 8), heatmap_size, 0.0, regression), 6)
    f, z = torch.randn(2, 64, width), torch.randn(2, 3, width)

    def pack(outs):  # heatmap, log size and (if built) the regressed centre, one tensor
        return torch.cat([o.flatten(1) for o in outs if o is not None], dim=1)

    _assert_same_function(
        d, lambda a, b: pack(d(a, b)), lambda a, b: pack(ref_decoder(d, a, b)), (f, z)
    )


@pytest.mark.parametrize("grid", [(4, 4), (6, 9), (32, 32)])
def test_separable_gaussian_grid_equals_the_2d_formula(grid):
    center = torch.rand(3, 2, dtype=torch.float64)
    torch.testing.assert_close(
        gaussian_grid(center, grid, 0.12), ref_gaussian_grid(center, grid, 0.12)
    )
    prior = MemoryPrior(C, grid, 1.0, 0.12)  # keeps the cell centres as buffers
    p32 = center.float()
    torch.testing.assert_close(
        gaussian_grid(p32, grid, 0.12, (prior.xs, prior.ys)), ref_gaussian_grid(p32, grid, 0.12)
    )
    assert "xs" not in prior.state_dict() and "ys" not in prior.state_dict()


def test_state_dict_keys_of_the_paper_heads_are_unchanged():
    """Spot check of the keys the shipped checkpoint and running trainings rely on."""
    keys = set(SurgLATHeads(SurgLATConfig()).state_dict())
    for k in (
        "decoder.conv.0.weight",
        "decoder.state_to_token.q.weight",
        "decoder.film.weight",
        "mixer.dense.0.qkv.weight",
        "mixer.read.attn.in_proj_weight",
        "memory.evidence.attn.out_proj.weight",
        "prior.alpha",
        "projection.proj.weight",
    ):
        assert k in keys
    assert not any(k.endswith((".xs", ".ys")) for k in keys)


def test_shipped_checkpoint_decoder_and_memory_equal_the_references():
    """Trained weights (non-zero FiLM, ages): the folded decoder and the readers still agree."""
    heads = load_model(SHIPPED_CHECKPOINT).heads.eval()
    c, g = heads.config.hidden_dim, heads.config.grid
    torch.manual_seed(0)
    f, z = torch.randn(1, g * g, c), torch.randn(1, heads.config.num_state_tokens, c)
    with torch.no_grad():
        fast = heads.decoder(f, z)
        ref = ref_decoder(heads.decoder, f, z)
        for a, b in zip(fast[:2], ref[:2], strict=True):
            torch.testing.assert_close(a, b, **TOL)
        s = torch.randn(1, heads.config.num_evidence_tokens, c)
        for reader in (heads.memory.evidence, heads.memory.short_read, heads.mixer.read):
            torch.testing.assert_close(reader(z, s), ref_cross_attention(reader, z, s), **TOL)
