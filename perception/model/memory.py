"""Source-selective causal latent memory (paper Sec. III-B-3).

Shape legend: B batch, K state tokens, C hidden width, M evidence tokens,
Ns / Nl short / long cache capacity (states), P prototypes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from perception.model.attention import CrossAttention, FeedForward, FewQueryCrossAttention


@dataclass(frozen=True)
class MemoryState:
    """Everything SurgLAT carries from frame t-1 to frame t.

    z: (B, K, C) latent state Z_{t-1}.
    short: (B, Ns, K, C) ring of the last Ns states; the newest `short_len` are valid (at the end).
    long: (B, Nl, K, C) ring of the last Nl pushed states; the newest `long_len` are valid.
    step: frames processed since reset.
    """

    z: torch.Tensor
    short: torch.Tensor
    long: torch.Tensor
    short_len: int
    long_len: int
    step: int

    def detach(self) -> MemoryState:
        """Cut the autograd graph (stage-2 streaming carries the values, not the gradients)."""
        return replace(self, z=self.z.detach(), short=self.short.detach(), long=self.long.detach())


def _push(cache: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Drop the oldest entry, append z: cache (B, N, K, C), z (B, K, C). Constant cost in t."""
    return torch.cat([cache[:, 1:], z.unsqueeze(1)], dim=1)


class LMPool(nn.Module):
    """P^l = LMPool(Z_l): P learnable queries attend over the long-cache tokens.

    tokens: (B, L, C) -> prototypes (B, P, C).
    """

    def __init__(self, hidden_dim: int, num_heads: int, num_prototypes: int, dropout: float):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_prototypes, hidden_dim) * 0.02)
        self.attn = FewQueryCrossAttention(hidden_dim, num_heads, dropout)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        q = self.queries.unsqueeze(0).expand(tokens.shape[0], -1, -1)
        return q + self.attn(q, tokens)


class SourceSelectiveMemory(nn.Module):
    """The latent state update of SurgLAT.

        E_t   = CrossAttn(Z_{t-1}, S_t)
        R^s_t = CrossAttn(E_t, Z_s)                       (short cache)
        P^l_t = LMPool(Z_l);  R^l_t = CrossAttn(E_t + R^s_t, P^l_t)
        [w^c, w^s, w^l] = Softmax(MLP([mean E_t, mean R^s_t, mean R^l_t]))
        dZ_t  = w^c E_t + w^s R^s_t + w^l R^l_t
        Z^_t  = Z_{t-1} + gamma dZ_t     (gamma learnable, initialised to 0.1)
        Z_t   = LN(Z^_t + FFN(Z^_t))

    The final LayerNorm is the project's addition: with the literal update the pre-norm FFN
    adds a roughly constant vector every frame, so ||Z_t|| grew linearly (about 4 per frame in
    a trained model) and the state, and with it the prior centre, froze after a few dozen
    frames. Normalising Z_t keeps the recurrence bounded over arbitrarily long streams.

    A disabled source (config switch) gets weight 0; an empty cache contributes a zero residual.
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        num_state: int,
        short_cache: int,
        long_cache: int,
        long_stride: int,
        num_prototypes: int,
        gamma_init: float,
        dropout: float,
        use_short: bool,
        use_long: bool,
    ):
        super().__init__()
        self.hidden_dim = hidden_dim
        self.num_state = num_state
        self.short_cache = short_cache
        self.long_cache = long_cache
        self.long_stride = long_stride
        self.use_short = use_short
        self.use_long = use_long
        self.z_init = nn.Parameter(torch.randn(num_state, hidden_dim) * 0.02)  # Z_0
        self.evidence = CrossAttention(hidden_dim, num_heads, dropout)
        self.short_read = CrossAttention(hidden_dim, num_heads, dropout)
        self.long_read = CrossAttention(hidden_dim, num_heads, dropout)
        self.lmpool = LMPool(hidden_dim, num_heads, num_prototypes, dropout)
        # age embeddings tell the readers how old a cached state is (index 0 = oldest slot)
        self.short_age = nn.Parameter(torch.zeros(short_cache, 1, hidden_dim))
        self.long_age = nn.Parameter(torch.zeros(long_cache, 1, hidden_dim))
        self.router = nn.Sequential(
            nn.LayerNorm(3 * hidden_dim),
            nn.Linear(3 * hidden_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, 3),
        )
        self.gamma = nn.Parameter(torch.tensor(float(gamma_init)))
        self.ffn = FeedForward(hidden_dim, 4, dropout)
        self.state_norm = nn.LayerNorm(hidden_dim)
        mask = torch.tensor(
            [0.0, 0.0 if use_short else float("-inf"), 0.0 if use_long else float("-inf")]
        )
        self.register_buffer("source_mask", mask, persistent=False)

    def init_state(self, batch: int, device: torch.device | str | None = None) -> MemoryState:
        dev = self.z_init.device if device is None else torch.device(device)
        z = self.z_init.to(dev).unsqueeze(0).expand(batch, -1, -1).contiguous()
        k, c = self.num_state, self.hidden_dim
        return MemoryState(
            z=z,
            short=torch.zeros(batch, self.short_cache, k, c, device=dev, dtype=z.dtype),
            long=torch.zeros(batch, self.long_cache, k, c, device=dev, dtype=z.dtype),
            short_len=0,
            long_len=0,
            step=0,
        )

    def _read_cache(
        self,
        query: torch.Tensor,
        cache: torch.Tensor,
        length: int,
        age: torch.Tensor,
        reader: CrossAttention,
        pool: LMPool | None,
    ) -> torch.Tensor:
        if length == 0:
            return torch.zeros_like(query)
        b, n, k, c = cache.shape
        tokens = (cache[:, n - length :] + age[n - length :]).reshape(b, length * k, c)
        if pool is not None:
            tokens = pool(tokens)
        return reader(query, tokens)

    def forward(
        self, s: torch.Tensor, z_prev: torch.Tensor, state: MemoryState
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """s: (B, M, C) evidence tokens, z_prev: (B, K, C) -> Z_t (B, K, C), weights (B, 3)."""
        e = self.evidence(z_prev, s)  # E_t (B, K, C)
        if self.use_short:
            r_s = self._read_cache(
                e, state.short, state.short_len, self.short_age, self.short_read, None
            )
        else:
            r_s = torch.zeros_like(e)
        if self.use_long:
            r_l = self._read_cache(
                e + r_s, state.long, state.long_len, self.long_age, self.long_read, self.lmpool
            )
        else:
            r_l = torch.zeros_like(e)
        pooled = torch.cat([e.mean(1), r_s.mean(1), r_l.mean(1)], dim=-1)  # (B, 3C)
        w = torch.softmax(self.router(pooled) + self.source_mask, dim=-1)  # (B, 3)
        dz = w[:, 0, None, None] * e + w[:, 1, None, None] * r_s + w[:, 2, None, None] * r_l
        z_hat = z_prev + self.gamma * dz
        return self.state_norm(z_hat + self.ffn(z_hat)), w

    def advance(self, state: MemoryState, z: torch.Tensor) -> MemoryState:
        """Push Z_t into the caches; both caches keep a fixed capacity."""
        short, short_len = state.short, state.short_len
        if self.use_short:
            short, short_len = _push(short, z), min(short_len + 1, self.short_cache)
        long, long_len = state.long, state.long_len
        if self.use_long and state.step % self.long_stride == 0:
            long, long_len = _push(long, z), min(long_len + 1, self.long_cache)
        return MemoryState(
            z=z, short=short, long=long, short_len=short_len, long_len=long_len, step=state.step + 1
        )
