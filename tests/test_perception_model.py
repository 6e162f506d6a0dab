"""SurgLAT components: shapes at each stage, equivalences, causality, bounded memory."""

from __future__ import annotations

import pytest
import torch

from perception.backbones import CNNEncoder
from perception.config import SurgLATConfig
from perception.errors import InvalidConfig, InvalidShape
from perception.model import SurgLAT, SurgLATHeads
from perception.model.attention import StateToTokenAttention
from perception.model.embedding import TokenProjection
from perception.model.memory import SourceSelectiveMemory
from perception.model.mixer import SpatialTransformer
from perception.model.prior import MemoryPrior, gaussian_grid

B, G, D, C = 2, 8, 12, 16


def tiny_config(**kw) -> SurgLATConfig:
    base = dict(
        input_size=32,
        grid=G,
        embed_dim=D,
        hidden_dim=C,
        num_heads=2,
        num_evidence_tokens=5,
        num_state_tokens=3,
        short_cache=4,
        long_cache=6,
        num_prototypes=2,
        heatmap_size=G,
    )
    base.update(kw)
    return SurgLATConfig(**base)


def test_paper_defaults():
    c = SurgLATConfig()
    assert (c.input_size, c.grid, c.hidden_dim) == (512, 32, 256)
    assert (c.num_evidence_tokens, c.num_state_tokens, c.short_cache, c.long_cache) == (
        16,
        4,
        16,
        64,
    )
    assert c.gamma_init == 0.1 and c.center_decoding == "axis" and c.heatmap_size == 32


def test_stage_shapes():
    torch.manual_seed(0)
    tokens = torch.randn(B, G * G, D)
    f = TokenProjection(D, C, (G, G))(tokens)
    assert f.shape == (B, G * G, C)
    z = torch.randn(B, 3, C)
    f_prior, p, a = MemoryPrior(C, (G, G), 1.0, 0.1)(f, z)
    assert f_prior.shape == f.shape and p.shape == (B, 2) and a.shape == (B, G * G)
    assert torch.all((p > 0) & (p < 1))
    f_ref, s = SpatialTransformer(C, 2, 1, 2, 5, 0.0)(f_prior)
    assert f_ref.shape == (B, G * G, C) and s.shape == (B, 5, C)
    mem = SourceSelectiveMemory(C, 2, 3, 4, 6, 1, 2, 0.1, 0.0, True, True)
    state = mem.init_state(B)
    z_new, w = mem(s, state.z, state)
    assert z_new.shape == (B, 3, C) and w.shape == (B, 3)
    torch.testing.assert_close(w.sum(-1), torch.ones(B))
    heads = SurgLATHeads(tiny_config(heatmap_size=16))
    out, st = heads.step(tokens, heads.init_state(B))
    assert out.heatmap.shape == (B, 16, 16) and out.center.shape == (B, 2)
    assert out.log_size.shape == (B, 2) and out.box.shape == (B, 4) and out.score.shape == (B,)
    assert (
        st.z.shape == (B, 3, C) and st.short.shape == (B, 4, 3, C) and st.long.shape == (B, 6, 3, C)
    )


def test_prior_modulation_is_f_times_one_plus_alpha_a():
    prior = MemoryPrior(C, (G, G), alpha=0.7, sigma=0.15)
    f = torch.randn(1, G * G, C)
    z = torch.randn(1, 3, C)
    with torch.no_grad():
        f_prior, p, a = prior(f, z)
    torch.testing.assert_close(f_prior, f * (1 + 0.7 * a.unsqueeze(-1)))
    # the Gaussian peaks at the cell nearest p
    peak = int(a.argmax())
    assert abs((peak % G + 0.5) / G - float(p[0, 0])) <= 0.5 / G + 1e-6
    assert abs((peak // G + 0.5) / G - float(p[0, 1])) <= 0.5 / G + 1e-6


def test_gaussian_grid_value():
    a = gaussian_grid(torch.tensor([[0.5, 0.5]]), (4, 4), 0.25)
    # cell (1, 1) centre is (0.375, 0.375): distance^2 = 2 * 0.125^2
    assert float(a[0, 5]) == pytest.approx(
        float(torch.exp(torch.tensor(-2 * 0.125**2 / (2 * 0.0625))))
    )


def test_state_to_token_attention_equals_multihead_attention():
    torch.manual_seed(1)
    m = StateToTokenAttention(C, 4)
    q, z = torch.randn(2, 10, C), torch.randn(2, 3, C)
    mha = torch.nn.MultiheadAttention(C, 4, batch_first=True)
    with torch.no_grad():
        mha.in_proj_weight.copy_(torch.cat([m.q.weight, m.k.weight, m.v.weight]))
        mha.in_proj_bias.copy_(torch.cat([m.q.bias, m.k.bias, m.v.bias]))
        mha.out_proj.weight.copy_(m.o.weight)
        mha.out_proj.bias.copy_(m.o.bias)
    kv = m.norm_kv(z)
    ref, _ = mha(m.norm_q(q), kv, kv)
    torch.testing.assert_close(m(q, z), ref, atol=1e-5, rtol=1e-5)


def test_gamma_initialised_and_learnable():
    heads = SurgLATHeads(tiny_config(gamma_init=0.1))
    assert heads.memory.gamma.requires_grad and float(heads.memory.gamma.detach()) == pytest.approx(
        0.1
    )


def _model(**kw) -> SurgLAT:
    torch.manual_seed(0)
    enc = CNNEncoder(input_size=32, embed_dim=D, depth=2, width=8)
    return SurgLAT(enc, tiny_config(**kw)).eval()


@pytest.mark.parametrize("decoding", ["axis", "full", "regression"])
def test_causality(decoding):
    model = _model(center_decoding=decoding)
    torch.manual_seed(3)
    x = torch.rand(1, 8, 3, 32, 32)
    y = x.clone()
    y[:, 5:] = torch.rand(1, 3, 3, 32, 32)  # change the future only
    with torch.no_grad():
        a, _ = model(x)
        b, _ = model(y)
    torch.testing.assert_close(a.heatmap[:, :5], b.heatmap[:, :5])
    torch.testing.assert_close(a.center[:, :5], b.center[:, :5])
    assert not torch.allclose(a.heatmap[:, 5:], b.heatmap[:, 5:])


def test_memory_influences_later_frames():
    """With memory on, the output at t depends on earlier frames; the ablation's does not."""
    torch.manual_seed(4)
    x = torch.rand(1, 6, 3, 32, 32)
    y = x.clone()
    y[:, :3] = torch.rand(1, 3, 3, 32, 32)  # change the past only
    for cfg, depends in (
        ({}, True),
        (
            {
                "use_prior": False,
                "use_short_memory": False,
                "use_long_memory": False,
                "recurrent_state": False,
            },
            False,
        ),
    ):
        model = _model(**cfg)
        with torch.no_grad():
            a, _ = model(x)
            b, _ = model(y)
        assert (not torch.allclose(a.heatmap[:, 5], b.heatmap[:, 5])) == depends


def test_sequence_equals_stepwise():
    model = _model()
    x = torch.rand(1, 5, 3, 32, 32)
    with torch.no_grad():
        seq, _ = model(x)
        state = model.init_state(1)
        for t in range(5):
            out, state = model.step(x[:, t], state)
            torch.testing.assert_close(out.center, seq.center[:, t])


def test_caches_bounded_over_long_stream():
    heads = SurgLATHeads(tiny_config(short_cache=4, long_cache=6, long_stride=2)).eval()
    state = heads.init_state(1)
    tokens = torch.randn(1, G * G, D)
    shapes = set()
    with torch.no_grad():
        for _ in range(40):
            _, state = heads.step(tokens, state)
            shapes.add((tuple(state.short.shape), tuple(state.long.shape)))
    assert shapes == {((1, 4, 3, C), (1, 6, 3, C))}
    assert state.short_len == 4 and state.long_len == 6 and state.step == 40


def test_disabled_sources_get_zero_weight():
    heads = SurgLATHeads(tiny_config(use_short_memory=False, use_long_memory=False)).eval()
    state = heads.init_state(1)
    with torch.no_grad():
        for _ in range(3):
            out, state = heads.step(torch.randn(1, G * G, D), state)
    torch.testing.assert_close(out.weights, torch.tensor([[1.0, 0.0, 0.0]]))
    assert state.short_len == 0 and state.long_len == 0


def test_bad_config_and_shapes():
    with pytest.raises(InvalidConfig, match="hidden_dim"):
        SurgLATConfig(hidden_dim=30, num_heads=4)
    with pytest.raises(InvalidConfig, match="center_decoding"):
        SurgLATConfig(center_decoding="argmax")
    with pytest.raises(InvalidConfig, match="grid"):
        SurgLAT(CNNEncoder(input_size=32, embed_dim=D, depth=3, width=8), tiny_config())
    heads = SurgLATHeads(tiny_config())
    with pytest.raises(InvalidShape, match=r"\(B, 64, 12\)"):
        heads.step(torch.randn(1, 10, D), heads.init_state(1))


def test_few_query_cross_attention_equals_cross_attention():
    from perception.model.attention import CrossAttention, FewQueryCrossAttention

    torch.manual_seed(2)
    ref = CrossAttention(C, 4)
    fast = FewQueryCrossAttention(C, 4)
    fast.load_state_dict(ref.state_dict())
    q, x = torch.randn(2, 5, C), torch.randn(2, 50, C)
    torch.testing.assert_close(fast(q, x), ref(q, x), atol=1e-5, rtol=1e-5)


def test_state_norm_stays_bounded_over_long_stream():
    """Z_t is layer-normalised: its norm is the same at frame 20 and frame 150."""
    torch.manual_seed(5)
    heads = SurgLATHeads(tiny_config()).eval()
    state = heads.init_state(1)
    norms = []
    with torch.no_grad():
        for _ in range(150):
            _, state = heads.step(torch.randn(1, G * G, D), state)
            norms.append(float(state.z.norm(dim=-1).mean()))
    assert norms[-1] == pytest.approx(norms[19], rel=0.2)
    assert max(norms) < 2.0 * C**0.5
