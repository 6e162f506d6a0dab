"""Pre-norm attention building blocks shared by the SurgLAT components."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class CrossAttention(nn.Module):
    """CrossAttn(Q, K, V) with pre-normalised queries and keys; returns the attention output only.

    query: (B, Nq, C), context: (B, Nk, C) -> (B, Nq, C). The caller adds any residual.

    The parameters live in an nn.MultiheadAttention (`attn`); `forward` applies the same packed
    projections itself and calls scaled_dot_product_attention, which is what
    nn.MultiheadAttention does for need_weights=False, minus its per-call argument checks
    (these blocks see 4 to 64 tokens, where the checks cost more than the arithmetic).
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        attn = self.attn
        b, m, c = query.shape
        n = context.shape[1]
        nh = attn.num_heads
        w, bias = attn.in_proj_weight, attn.in_proj_bias  # rows [W_q; W_k; W_v]
        q = F.linear(self.norm_q(query), w[:c], bias[:c]).view(b, m, nh, c // nh)
        kv = F.linear(self.norm_kv(context), w[c:], bias[c:]).view(b, n, 2, nh, c // nh)
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, nh, Nk, C / nh)
        out = F.scaled_dot_product_attention(
            q.transpose(1, 2), k, v, dropout_p=attn.dropout if self.training else 0.0
        )  # (B, nh, Nq, C / nh)
        return attn.out_proj(out.transpose(1, 2).reshape(b, m, c))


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
        # residuals added in place into the fresh linear outputs (autograd keeps a linear's
        # inputs, not its output): two fewer (B, N, C) temporaries per layer
        x = self.proj(attn.transpose(1, 2).reshape(b, n, c)).add_(x)
        return self.ffn(x).add_(x)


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

    def factors(
        self, query: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The two factors of the output: forward = attn^T @ values + b_o.

        attn: (B, nh*K, N), rows (head h, state j): a^h_ij, each head's K rows sum to 1 per i.
        values: (B, nh*K, C), rows W_o^h v_j^h (the head-h slice of W_o times v_j^h).
        """
        b, k_n, c = state.shape
        nh, hd = self.num_heads, self.head_dim
        kv = self.norm_kv(state)
        keys = self.k(kv).view(b, k_n, nh, hd) * hd**-0.5  # (B, K, nh, hd), scale folded in
        # fold W_q into the keys: logits_ij = LN(f_i) . (W_q^h)^T k_j^h + b_q^h . k_j^h
        keys_in = torch.einsum("bkhd,hdc->bhkc", keys, self.q.weight.view(nh, hd, c))
        bias = torch.einsum("bkhd,hd->bhk", keys, self.q.bias.view(nh, hd))  # (B, nh, K)
        q = self.norm_q(query)  # (B, N, C)
        # (B, nh*K, N): the softmax then runs over K with the N tokens contiguous (vectorised)
        logits = torch.baddbmm(
            bias.reshape(b, nh * k_n, 1), keys_in.reshape(b, nh * k_n, c), q.transpose(1, 2)
        )
        attn = torch.softmax(logits.view(b, nh, k_n, -1), dim=2).view(b, nh * k_n, -1)
        values = self.v(kv).view(b, k_n, nh, hd)
        w_o = self.o.weight.view(c, nh, hd)
        values_out = torch.einsum("bkhd,chd->bhkc", values, w_o)  # (B, nh, K, C): W_o^h v_j^h
        return attn, values_out.reshape(b, nh * k_n, c)

    def forward(self, query: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        attn, values = self.factors(query, state)
        return torch.baddbmm(self.o.bias, attn.transpose(1, 2), values)  # (B, N, C)


class FewQueryCrossAttention(CrossAttention):
    """CrossAttention for few queries over many keys (evidence tokens reading h*w tokens).

    Same parameters and result as `CrossAttention`, evaluated in the cheap order: the key
    projection is folded into the queries (q_i^T W_k x_j = (W_k^T q_i)^T x_j) and the value
    projection is applied after pooling (sum_j a_ij W_v x_j = W_v sum_j a_ij x_j), so no
    (N, C) key or value tensor is built. The key bias adds q_i^T b_k to every logit of query i,
    which the softmax over j cancels, so it is left out.
    query: (B, M, C), context: (B, N, C) -> (B, M, C).
    """

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        attn = self.attn
        if self.training and attn.dropout > 0:
            return super().forward(query, context)
        b, m, c = query.shape
        nh = attn.num_heads
        hd = c // nh
        w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
        b_q, _, b_v = attn.in_proj_bias.chunk(3)
        x = self.norm_kv(context)  # (B, N, C)
        q = F.linear(self.norm_q(query), w_q, b_q).view(b, m, nh, hd) * hd**-0.5
        q_in = torch.einsum("bmhd,hdc->bhmc", q, w_k.view(nh, hd, c))  # (B, nh, M, C)
        logits = torch.bmm(q_in.reshape(b, nh * m, c), x.transpose(1, 2))  # (B, nh*M, N)
        pooled = torch.bmm(torch.softmax(logits, dim=-1), x).view(b, nh, m, c)
        v = torch.einsum("bhmc,hdc->bmhd", pooled, w_v.view(nh, hd, c)) + b_v.view(nh, hd)
        return attn.out_proj(v.reshape(b, m, c))
