"""Pre-norm attention building blocks shared by the SurgLAT components."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class CrossAttention(nn.Module):
    """CrossAttn(Q, K, V) with pre-normalised queries and keys; returns the attention output only.

    query: (B, Nq, C), context: (B, Nk, C) -> (B, Nq, C). The caller adds any residual.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        kv = self.norm_kv(context)
        out, _ = self.attn(self.norm_q(query), kv, kv, need_weights=False)
        return out


class FeedForward(nn.Module):
    """Pre-norm two-layer MLP; returns the update only (the caller adds the residual)."""

    def __init__(self, dim: int, ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, dim * ratio),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(dim * ratio, dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SelfAttentionLayer(nn.Module):
    """Pre-norm transformer layer: x = x + SelfAttn(LN(x)); x = x + FFN(LN(x)).

    Uses torch's fused scaled_dot_product_attention (no (N, N) weight tensor is returned).
    x: (B, N, C) -> (B, N, C).
    """

    def __init__(self, dim: int, num_heads: int, ffn_ratio: int, dropout: float):
        super().__init__()
        self.num_heads = num_heads
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ffn = FeedForward(dim, ffn_ratio, dropout)
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(self.norm(x)).view(b, n, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, heads, N, C / heads)
        attn = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.dropout if self.training else 0.0
        )
        x = x + self.proj(attn.transpose(1, 2).reshape(b, n, c))
        return x + self.ffn(x)


class StateToTokenAttention(nn.Module):
    """CrossAttn(F, Z, Z) for many queries (h*w dense tokens) and few keys (K state tokens).

    Exactly multi-head attention softmax(q_i^T k_j / sqrt(d)) W_o v_j, but evaluated in the
    cheap order: since q_i^T k_j = LN(f_i)^T (W_q^T k_j) and W_o sum_j a_ij v_j =
    sum_j a_ij (W_o v_j), the large projections act on the K state tokens only.
    Cost O(N K C) instead of O(N C^2).  query: (B, N, C), state: (B, K, C) -> (B, N, C).
    """

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        b, k_n, c = state.shape
        nh, hd = self.num_heads, self.head_dim
        kv = self.norm_kv(state)
        keys = self.k(kv).view(b, k_n, nh, hd)  # (B, K, nh, hd)
        # fold W_q into the keys: logits_ij = LN(f_i) . (W_q^h)^T k_j^h + b_q^h . k_j^h
        w_q = self.q.weight.view(nh, hd, c)  # (nh, hd, C)
        keys_in = torch.einsum("bkhd,hdc->bhkc", keys, w_q)  # (B, nh, K, C)
        bias = torch.einsum("bkhd,hd->bhk", keys, self.q.bias.view(nh, hd))  # (B, nh, K)
        q = self.norm_q(query)  # (B, N, C)
        logits = (torch.einsum("bnc,bhkc->bhnk", q, keys_in) + bias.unsqueeze(2)) / hd**0.5
        attn = torch.softmax(logits, dim=-1)  # (B, nh, N, K)
        values = self.v(kv).view(b, k_n, nh, hd)
        w_o = self.o.weight.view(c, nh, hd)
        values_out = torch.einsum("bkhd,chd->bhkc", values, w_o)  # (B, nh, K, C): W_o^h v_j^h
        return torch.einsum("bhnk,bhkc->bnc", attn, values_out) + self.o.bias


class FewQueryCrossAttention(CrossAttention):
    """CrossAttention for few queries over many keys (evidence tokens reading h*w tokens).

    Same parameters and result as `CrossAttention`, evaluated in the cheap order: the key
    projection is folded into the queries (q_i^T W_k x_j = (W_k^T q_i)^T x_j) and the value
    projection is applied after pooling (sum_j a_ij W_v x_j = W_v sum_j a_ij x_j), so no
    (N, C) key or value tensor is built. query: (B, M, C), context: (B, N, C) -> (B, M, C).
    """

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        attn = self.attn
        if self.training and attn.dropout > 0:
            return super().forward(query, context)
        b, m, c = query.shape
        nh = attn.num_heads
        hd = c // nh
        w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
        b_q, b_k, b_v = attn.in_proj_bias.chunk(3)
        x = self.norm_kv(context)  # (B, N, C)
        q = F.linear(self.norm_q(query), w_q, b_q).view(b, m, nh, hd)
        q_in = torch.einsum("bmhd,hdc->bhmc", q, w_k.view(nh, hd, c))  # (B, nh, M, C)
        bias = torch.einsum("bmhd,hd->bhm", q, b_k.view(nh, hd))  # q . b_k
        logits = (torch.einsum("bhmc,bnc->bhmn", q_in, x) + bias.unsqueeze(-1)) / hd**0.5
        a = torch.softmax(logits, dim=-1)  # (B, nh, M, N)
        pooled = torch.einsum("bhmn,bnc->bhmc", a, x)  # (B, nh, M, C)
        v = torch.einsum("bhmc,hdc->bmhd", pooled, w_v.view(nh, hd, c)) + b_v.view(nh, hd)
        return attn.out_proj(v.reshape(b, m, c))
