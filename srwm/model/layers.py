"""Shared building blocks: attention with additive bias, MLP, transformer blocks, AdaLN-zero."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


class MLP(nn.Module):
    """Two-layer GELU MLP: (..., D_in) -> (..., D_out)."""

    def __init__(self, dim_in: int, hidden: int, dim_out: int | None = None, norm: nn.Module | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim_in, hidden)
        self.norm = norm if norm is not None else nn.Identity()
        self.fc2 = nn.Linear(hidden, dim_out or dim_in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.norm(self.fc1(x))))


def masked_bias(key_mask: torch.Tensor | None, bias: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor | None:
    """Combine a boolean key mask (B, Nk) (True = keep) and an additive bias (B, h|1, Nq, Nk)."""
    if key_mask is None:
        return bias
    m = torch.zeros(key_mask.shape, dtype=dtype, device=key_mask.device)
    m = m.masked_fill(~key_mask, float("-inf"))
    m = rearrange(m, "b k -> b 1 1 k")
    return m if bias is None else bias + m


class Attention(nn.Module):
    """Multi-head (cross-)attention with an optional additive logit bias.

    x: (B, Nq, D); context: (B, Nk, Dc) (defaults to x); bias: (B, h|1, Nq, Nk);
    key_mask: (B, Nk) bool, True = attend. Returns (B, Nq, D) and, when asked,
    the head-averaged attention weights (B, Nq, Nk).
    """

    def __init__(self, dim: int, heads: int, dim_head: int | None = None, context_dim: int | None = None):
        super().__init__()
        dim_head = dim_head or dim // heads
        inner = heads * dim_head
        self.heads = heads
        self.scale = dim_head**-0.5
        self.to_q = nn.Linear(dim, inner)
        self.to_kv = nn.Linear(context_dim or dim, 2 * inner)
        self.to_out = nn.Linear(inner, dim)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
        causal: bool = False,
        return_weights: bool = False,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ):
        q = rearrange(self.to_q(x), "b n (h d) -> b h n d", h=self.heads)
        k, v = self.project_kv(x if context is None else context) if kv is None else kv
        attn_bias = masked_bias(key_mask, bias, q.dtype)
        if causal:
            nq, nk = q.shape[-2], k.shape[-2]
            c = torch.ones(nq, nk, dtype=torch.bool, device=q.device).tril(nk - nq)
            c = torch.zeros(nq, nk, dtype=q.dtype, device=q.device).masked_fill(~c, float("-inf"))
            attn_bias = c if attn_bias is None else attn_bias + c
        if return_weights:
            logits = torch.einsum("bhqd,bhkd->bhqk", q, k) * self.scale
            if attn_bias is not None:
                logits = logits + attn_bias
            w = logits.softmax(dim=-1)
            out = torch.einsum("bhqk,bhkd->bhqd", w, v)
            out = self.to_out(rearrange(out, "b h n d -> b n (h d)"))
            return out, w.mean(dim=1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_bias)
        return self.to_out(rearrange(out, "b h n d -> b n (h d)"))

    def project_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Nk, Dc) -> keys and values (B, h, Nk, d); lets a caller reuse them across calls."""
        k, v = rearrange(self.to_kv(context), "b n (two h d) -> two b h n d", two=2, h=self.heads)
        return k, v


class Block(nn.Module):
    """Pre-LN transformer block: self-attention, optional cross-attention, MLP. (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, cross: bool = False, context_dim: int | None = None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.cross = cross
        if cross:
            self.norm_c = nn.LayerNorm(dim)
            self.cross_attn = Attention(dim, heads, context_dim=context_dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
        causal: bool = False,
        context_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``context_kv`` = ``cross_attn.project_kv(context)`` when the caller reuses it across calls."""
        x = x + self.attn(self.norm1(x), key_mask=key_mask, causal=causal)
        if self.cross:
            x = x + self.cross_attn(self.norm_c(x), context, key_mask=context_mask, kv=context_kv)
        return x + self.mlp(self.norm2(x))


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class AdaLNZeroBlock(nn.Module):
    """DiT-style block whose LayerNorms are modulated by a condition, zero-initialised.

    x: (B, N, D); cond: (B, N, Dc) per token or (B, Dc) broadcast over tokens.
    The modulation layer starts at zero, so at initialisation the block is the
    identity and the condition cannot perturb the representation until trained.
    Optional pre-LN cross-attention to context tokens (B, Nk, Dk); ``dropout`` on the
    self-attention and MLP branches (LeWM's predictor uses 0.1).
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_dim: int,
        cond_dim: int,
        dim_head: int | None = None,
        cross: bool = False,
        context_dim: int | None = None,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = Attention(dim, heads, dim_head=dim_head)
        self.cross = cross
        if cross:
            self.norm_c = nn.LayerNorm(dim)
            self.cross_attn = Attention(dim, heads, context_dim=context_dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = MLP(dim, mlp_dim)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 6 * dim))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(
        self,
        x: torch.Tensor,
        cond: torch.Tensor,
        context: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
        causal: bool = False,
        mod: torch.Tensor | None = None,
        context_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
        context_bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``mod`` = precomputed ``modulation(cond)``; ``context_kv`` = ``cross_attn.project_kv(context)``;
        ``context_bias`` = additive key bias replacing ``context_mask`` (all reusable across solver steps)."""
        if mod is None:
            mod = self.modulation(cond)
        s1, sc1, g1, s2, sc2, g2 = mod.chunk(6, dim=-1)
        x = x + g1 * self.drop(self.attn(modulate(self.norm1(x), s1, sc1), causal=causal))
        if self.cross:
            x = x + self.cross_attn(
                self.norm_c(x), context, bias=context_bias, key_mask=None if context_bias is not None else context_mask, kv=context_kv
            )
        return x + g2 * self.drop(self.mlp(modulate(self.norm2(x), s2, sc2)))

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """cond (B, Dc) or (B, N, Dc) -> (B, 1|N, 6D)."""
        mod = self.ada(cond)
        return rearrange(mod, "b d -> b 1 d") if mod.dim() == 2 else mod


class RoleLinear(nn.Module):
    """Separately parameterised linear map per token type: (B, S, Din) -> (B, S, Dout)."""

    def __init__(self, num_types: int, dim_in: int, dim_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_types, dim_in, dim_out))
        self.bias = nn.Parameter(torch.zeros(num_types, dim_out))
        nn.init.normal_(self.weight, std=dim_in**-0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bsi,sio->bso", x, self.weight) + self.bias


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) scalar times in [0, 1] -> (B, dim) sinusoidal features."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * 1000.0 * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb.to(t.dtype) if t.is_floating_point() else emb


class AttentionPool(nn.Module):
    """Q learned queries pool a token set: (B, N, D) + mask (B, N) -> (B, Q, D)."""

    def __init__(self, dim: int, heads: int, num_queries: int = 1, context_dim: int | None = None):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
        self.norm = nn.LayerNorm(context_dim or dim)
        self.attn = Attention(dim, heads, context_dim=context_dim)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        q = self.queries.expand(tokens.shape[0], -1, -1)
        return q + self.attn(q, self.norm(tokens), key_mask=mask)
