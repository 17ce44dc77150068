"""Flow-matching action head G_psi(eps; Z_t, l) (paper §4.7), shared by SR-WM and every baseline.

Convention: A^tau = tau * A + (1 - tau) * eps, velocity target A - eps; tau = 0 is
noise, tau = 1 is data. Sampling integrates with Euler steps. Suffix
inpainting pins the prefix to its anchored values before the first step and
after every solver step, and tells the network which steps are pinned.
"""

from __future__ import annotations

import torch
from einops import rearrange, repeat
from torch import nn

from .config import FlowConfig
from .layers import MLP, AdaLNZeroBlock, masked_bias, modulate, sinusoidal_embedding


def candidate_noise(seeds: torch.Tensor, shape: tuple[int, ...], device=None, dtype=torch.float32) -> torch.Tensor:
    """seeds (B, K) int -> (B, K, *shape) standard normal noise, one CPU generator per candidate.

    The noise of a candidate depends only on its seed, not on the batch, K or device.
    """
    out = torch.empty(*seeds.shape, *shape, dtype=torch.float32)
    g = torch.Generator(device="cpu")
    for idx in range(seeds.numel()):
        b, k = divmod(idx, seeds.shape[1])
        g.manual_seed(int(seeds[b, k]))
        out[b, k] = torch.randn(*shape, generator=g)
    return out.to(device=device, dtype=dtype)


def default_seeds(batch: int, k: int, base_seed: int = 0) -> torch.Tensor:
    """Seed of candidate k of sample b: base_seed + b * k_total + k."""
    return base_seed + torch.arange(batch * k, dtype=torch.long).view(batch, k)


class FlowMatchingHead(nn.Module):
    """Velocity field v_psi(A^tau, tau | cond) over an H-step chunk.

    a_tau: (B, H, A); tau: (B,); cond: (B, Nc, Dc) condition tokens (state + instruction);
    cond_mask: (B, Nc) bool; pinned: (B, H) bool (prefix pinned for inpainting) -> (B, H, A).
    """

    def __init__(self, cfg: FlowConfig, action_dim: int, chunk_len: int, cond_dim: int):
        super().__init__()
        w = cfg.width
        self.cfg = cfg
        self.chunk_len = chunk_len
        self.action_dim = action_dim
        self.in_proj = nn.Linear(action_dim + 1, w)
        self.pos_embed = nn.Parameter(torch.randn(1, chunk_len, w) * 0.02)
        self.time_mlp = MLP(w, w, w)
        self.cond_proj = nn.Linear(cond_dim, w)
        self.cond_pool = nn.Linear(cond_dim, w)
        self.blocks = nn.ModuleList(
            [
                AdaLNZeroBlock(w, cfg.heads, int(w * cfg.mlp_ratio), w, cross=True, context_dim=w)
                for _ in range(cfg.depth)
            ]
        )
        self.final_norm = nn.LayerNorm(w, elementwise_affine=False)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(w, 2 * w))
        nn.init.zeros_(self.final_ada[1].weight)
        nn.init.zeros_(self.final_ada[1].bias)
        self.out = nn.Linear(w, action_dim)

    def context(self, cond: torch.Tensor, cond_mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Project condition tokens once per call: -> (context (B, Nc, W), pooled (B, W))."""
        if cond_mask is None:
            pooled = cond.mean(1)
        else:
            m = cond_mask.to(cond.dtype)[..., None]
            pooled = (cond * m).sum(1) / m.sum(1).clamp_min(1.0)
        return self.cond_proj(cond), self.cond_pool(pooled)

    def velocity_from_context(self, a_tau, tau, ctx, pooled, cond_mask=None, pinned=None):
        if pinned is None:
            pinned = torch.zeros(a_tau.shape[:2], dtype=torch.bool, device=a_tau.device)
        x = self.in_proj(torch.cat([a_tau, pinned.to(a_tau.dtype)[..., None]], dim=-1)) + self.pos_embed
        c = self.time_mlp(sinusoidal_embedding(tau, x.shape[-1])) + pooled
        for blk in self.blocks:
            x = blk(x, c, context=ctx, context_mask=cond_mask)
        shift, scale = self.final_ada(c)[:, None].chunk(2, dim=-1)
        return self.out(modulate(self.final_norm(x), shift, scale))

    def forward(self, a_tau, tau, cond, cond_mask=None, pinned=None) -> torch.Tensor:
        ctx, pooled = self.context(cond, cond_mask)
        return self.velocity_from_context(a_tau, tau, ctx, pooled, cond_mask, pinned)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        cond_mask: torch.Tensor | None,
        num_candidates: int,
        steps: int | None = None,
        seeds: torch.Tensor | None = None,
        prefix: torch.Tensor | None = None,
        prefix_mask: torch.Tensor | None = None,
        noise_scale: float = 1.0,
    ) -> torch.Tensor:
        """K candidates per sample in one batched call -> (B, K, H, A).

        seeds: (B, K) int64 noise seeds (default ``default_seeds``); prefix (B, H, A)
        or (B, K, H, A) with prefix_mask (B, H) or (B, K, H) bool: those steps are
        pinned to ``prefix`` exactly, the rest is resampled (suffix inpainting).
        noise_scale: the initial noise's scale (1 = the trained prior; < 1 samples nearer the
        mode, 0 integrates the flow from zero noise: a registered evaluation setting).
        """
        b, k = cond.shape[0], num_candidates
        steps = steps or self.cfg.sample_steps
        seeds = default_seeds(b, k) if seeds is None else seeds
        a = rearrange(
            candidate_noise(seeds, (self.chunk_len, self.action_dim), cond.device, cond.dtype), "b k h a -> (b k) h a"
        ) * noise_scale
        ctx, pooled = self.context(cond, cond_mask)
        ctx = repeat(ctx, "b n d -> (b k) n d", k=k)
        pooled = repeat(pooled, "b d -> (b k) d", k=k)
        cmask = None if cond_mask is None else repeat(cond_mask, "b n -> (b k) n", k=k)
        pinned = anchor = None
        if prefix is not None and prefix_mask is not None:
            anchor = prefix if prefix.dim() == 4 else repeat(prefix, "b h a -> b k h a", k=k)
            pmask = prefix_mask if prefix_mask.dim() == 3 else repeat(prefix_mask, "b h -> b k h", k=k)
            anchor = rearrange(anchor, "b k h a -> (b k) h a").to(a.dtype)
            pinned = rearrange(pmask.bool(), "b k h -> (b k) h")
            a = torch.where(pinned[..., None], anchor, a)
        # everything that does not depend on the current iterate is computed once per call
        dt = 1.0 / steps
        taus = torch.arange(steps, device=a.device, dtype=a.dtype) * dt
        c_all = self.time_mlp(sinusoidal_embedding(taus, pooled.shape[-1]))[:, None] + pooled[None]  # (steps, BK, W)
        mods = [rearrange(blk.ada(c_all), "s n d -> s n 1 d") for blk in self.blocks]
        finals = rearrange(self.final_ada(c_all), "s n d -> s n 1 d").chunk(2, dim=-1)
        kvs = [blk.cross_attn.project_kv(ctx) for blk in self.blocks]
        bias = masked_bias(cmask, None, a.dtype)
        pin_f = (pinned if pinned is not None else torch.zeros(a.shape[:2], dtype=torch.bool, device=a.device)).to(a.dtype)
        pin_f = pin_f[..., None]
        for i in range(steps):
            x = self.in_proj(torch.cat([a, pin_f], dim=-1)) + self.pos_embed
            for blk, mod, kv in zip(self.blocks, mods, kvs):
                x = blk(x, None, mod=mod[i], context_kv=kv, context_bias=bias)
            v = self.out(modulate(self.final_norm(x), finals[0][i], finals[1][i]))
            a = a + dt * v
            if pinned is not None:
                a = torch.where(pinned[..., None], anchor, a)
        return rearrange(a, "(b k) h a -> b k h a", k=k)
