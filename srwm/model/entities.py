"""Patch-token augmentation, optional mask prior, and the soft entity encoder (paper §4.3).

Entity vector e = [appearance, geometry, motion, confidence] (eq. entity):
appearance = the query after the last iteration; geometry = per-view attention
centre, spread and mass; motion = an MLP of the attention-weighted temporal
feature differences of the patches the entity reads (a proxy for "temporal
displacement": entities are re-inferred per frame and their order is not a
persistent identity, so there is no per-entity centre track to difference);
confidence = sigmoid of a linear read of the query.

Mask prior (eq. mask-prior): alpha = softmax_i(q.k / sqrt(d) + lambda_seg M), M built
by ``MaskPrior``. The three training dropouts act per sample: the whole proposal
set, each proposal, and the bias coefficient (lambda_seg -> 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

from .config import EntityConfig
from .layers import MLP, Attention

GEOM_PER_VIEW = 5  # centre x, centre y, spread x, spread y, attention mass


def patch_coordinates(grid: int, num_views: int, device=None) -> torch.Tensor:
    """Normalised patch-centre coordinates in [0, 1] (x, y), tiled per view: (V * P, 2)."""
    c = (torch.arange(grid, device=device, dtype=torch.float32) + 0.5) / grid
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    xy = torch.stack([xx.flatten(), yy.flatten()], dim=-1)
    return repeat(xy, "p c -> (v p) c", v=num_views)


class PatchTokenAugmenter(nn.Module):
    """Add normalised coordinates, view identity and temporal differences to patch tokens.

    patch_tokens: (B, T, V, P, D) -> tokens (B, T, V*P, D), temporal differences (B, T, V*P, D).
    The first frame's difference is zero, or taken from ``prev`` (B, V, P, D), the frame before it.
    """

    def __init__(self, dim: int, num_views: int, grid: int, num_freqs: int = 8):
        super().__init__()
        self.grid = grid
        self.num_views = num_views
        self.register_buffer("freqs", 2.0 ** torch.arange(num_freqs).float() * torch.pi, persistent=False)
        self.register_buffer("coords", patch_coordinates(grid, num_views), persistent=False)
        self.norm = nn.LayerNorm(dim)
        self.coord_proj = nn.Linear(4 * num_freqs, dim)
        self.view_embed = nn.Parameter(torch.randn(num_views, dim) * 0.02)
        self.diff_proj = nn.Linear(dim, dim)

    def forward(self, patch_tokens: torch.Tensor, prev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        x = rearrange(patch_tokens, "b t v p d -> b t (v p) d")
        first = torch.zeros_like(x[:, :1]) if prev is None else x[:, :1] - rearrange(prev, "b v p d -> b 1 (v p) d")
        diff = torch.cat([first, x[:, 1:] - x[:, :-1]], dim=1)
        ang = self.coords[..., None] * self.freqs  # (VP, 2, F)
        fourier = rearrange(torch.cat([ang.sin(), ang.cos()], dim=-1), "n c f -> n (c f)")
        view = repeat(self.view_embed, "v d -> (v p) d", p=self.grid**2)
        tokens = self.norm(x) + self.coord_proj(fourier) + view + self.diff_proj(diff)
        return tokens, diff


@dataclass
class SoftEntities:
    """N exchangeable entity hypotheses for a batch of frames (leading dims ``*lead``)."""

    appearance: torch.Tensor  # (*lead, N, D)
    geometry: torch.Tensor  # (*lead, N, 5V)
    motion: torch.Tensor  # (*lead, N, Dm)
    confidence: torch.Tensor  # (*lead, N, 1) in (0, 1)
    attention: torch.Tensor  # (*lead, N, V*P), rows sum to 1

    @property
    def vector(self) -> torch.Tensor:
        """e = [appearance, geometry, motion, confidence]: (*lead, N, De)."""
        return torch.cat([self.appearance, self.geometry, self.motion, self.confidence], dim=-1)

    def permute(self, perm: torch.Tensor) -> "SoftEntities":
        """Reorder the entity axis (dim -2) by ``perm`` (N,)."""
        return SoftEntities(*(getattr(self, f).index_select(-2, perm) for f in self.__dataclass_fields__))

    def map(self, fn) -> "SoftEntities":
        return SoftEntities(*(fn(getattr(self, f)) for f in self.__dataclass_fields__))


class MaskPrior(nn.Module):
    """Proposal-to-patch affinities as an additive attention bias (eq. mask-prior).

    Proposals are per-view masks in any order; their identities are not entity
    addresses: each entity query softly picks proposals by content, so
    ``M[n, i] = sum_p a[n, p] m[p, i]`` with ``a = softmax_p(q_n . k_p)``.
    """

    def __init__(self, dim: int, grid: int):
        super().__init__()
        self.grid = grid
        self.norm = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(dim, dim)

    def patch_affinities(self, proposals: torch.Tensor) -> torch.Tensor:
        """proposals (B, V, Pn, Hm, Wm) in [0, 1] -> (B, V*Pn, V*P), zero outside the proposal's view."""
        b, v, pn = proposals.shape[:3]
        m = F.adaptive_avg_pool2d(rearrange(proposals.to(self.to_k.weight.dtype), "b v n h w -> (b v n) 1 h w"), self.grid)
        m = rearrange(m, "(b v n) 1 h w -> b v n (h w)", b=b, v=v)
        eye = torch.eye(v, device=m.device, dtype=m.dtype)
        m = torch.einsum("bvnp,vw->bvnwp", m, eye)
        return rearrange(m, "b v n w p -> b (v n) (w p)")

    def forward(
        self,
        queries: torch.Tensor,
        tokens: torch.Tensor,
        affinities: torch.Tensor,
        proposal_mask: torch.Tensor,
    ) -> torch.Tensor:
        """queries (B, N, D), tokens (B, VP, D), affinities (B, Pt, VP), mask (B, Pt) -> M (B, N, VP)."""
        w = affinities / affinities.sum(-1, keepdim=True).clamp_min(1e-6)
        prop = torch.einsum("bpi,bid->bpd", w, tokens)
        k = self.to_k(self.norm(prop))
        q = self.to_q(queries)
        logits = torch.einsum("bnd,bpd->bnp", q, k) * q.shape[-1] ** -0.5
        logits = logits.masked_fill(~proposal_mask[:, None, :], float("-inf"))
        any_valid = proposal_mask.any(-1)[:, None, None]
        a = torch.where(any_valid, logits, torch.zeros_like(logits)).softmax(-1) * any_valid
        return torch.einsum("bnp,bpi->bni", a, affinities)


class EntityIteration(nn.Module):
    """One round: queries cross-attend to all views' tokens (+bias), self-attend, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.cross = Attention(dim, heads)
        self.norm_s = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, heads)
        self.norm_m = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, q, tokens, bias=None, return_weights=False, normed=None):
        """q (B, N, D), tokens (B, VP, D), bias (B, h|1, N, VP); ``normed`` = ``normalize(tokens)``
        when the caller shares it across iterations -> (q, head-averaged weights (B, N, VP) or None)."""
        out, w = self.cross_attend(self.norm_q(q), self.normalize(tokens) if normed is None else normed, bias, return_weights)
        q = q + out
        q = q + self.self_attn(self.norm_s(q))
        q = q + self.mlp(self.norm_m(q))
        return q, w

    def normalize(self, tokens: torch.Tensor) -> torch.Tensor:
        """``norm_kv`` without its affine part (which ``cross_attend`` folds in): the same for every iteration."""
        return F.layer_norm(tokens, tokens.shape[-1:], eps=self.norm_kv.eps)

    def cross_attend(self, x, u, bias=None, return_weights=False):
        """= ``self.cross(x, self.norm_kv(tokens), bias)`` with u = ``normalize(tokens)`` (B, VP, D), to
        rounding, without projecting the VP tokens to keys and values (N = 6 queries read 128 tokens):
        with c = norm_kv(tokens) = u * gamma + beta and k = c Wk^T + bk, q.k = ((q Wk) * gamma) . u +
        a per-query constant (q.(Wk beta + bk)), which the softmax ignores; attention rows sum to 1,
        so sum_i w_i v_i = ((w u) * gamma + beta) Wv^T + bv. (bk has no effect on the output, so it
        gets no gradient, where the projected form gave it rounding noise.)"""
        a = self.cross
        h, (n, _, _) = a.heads, x.shape
        inner = a.to_q.out_features
        w_k, w_v = a.to_kv.weight[:inner], a.to_kv.weight[inner:]  # (h*dh, D) each
        gamma, beta = self.norm_kv.weight, self.norm_kv.bias
        q = rearrange(a.to_q(x), "n q (h d) -> h (n q) d", h=h)
        qk = torch.bmm(q, rearrange(w_k, "(h d) c -> h d c", h=h)) * gamma  # (h, n*Nq, D)
        qk = rearrange(qk, "h (n q) c -> n (h q) c", n=n)
        logits = rearrange(torch.bmm(qk, u.transpose(1, 2)) * a.scale, "n (h q) k -> n h q k", h=h)
        if bias is not None:
            logits = logits + bias
        w = logits.softmax(-1)  # (n, h, Nq, VP)
        pooled = torch.bmm(rearrange(w, "n h q k -> n (h q) k"), u) * gamma + beta  # (n, h*Nq, D)
        pooled = rearrange(pooled, "n (h q) c -> h (n q) c", h=h)
        bv = rearrange(a.to_kv.bias[inner:], "(h d) -> h 1 d", h=h)
        out = torch.baddbmm(bv, pooled, rearrange(w_v, "(h d) c -> h c d", h=h))  # (h, n*Nq, dh)
        out = a.to_out(rearrange(out, "h (n q) d -> n q (h d)", n=n))
        return out, (w.mean(dim=1) if return_weights else None)


class SoftEntityEncoder(nn.Module):
    """N learned queries iteratively cross-attend to multi-view patch tokens.

    One softmax over the patches of *all* views per query, so views compete for
    a shared set of hypotheses. tokens: (B, V*P, D), diff: (B, V*P, D);
    optional proposals (B, V, Pn, Hm, Wm) with mask (B, V, Pn) -> SoftEntities (B, N, ...).
    """

    def __init__(self, cfg: EntityConfig, dim: int, num_views: int, grid: int):
        super().__init__()
        self.cfg = cfg
        self.num_views = num_views
        self.grid = grid
        self.queries = nn.Parameter(torch.randn(cfg.num_entities, dim) * dim**-0.5)
        self.iterations = nn.ModuleList([EntityIteration(dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.iterations)])
        self.mask_prior = MaskPrior(dim, grid)
        self.motion = MLP(dim, dim, cfg.motion_dim)
        self.confidence = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 1))
        self.out_norm = nn.LayerNorm(dim)
        self.register_buffer("coords", patch_coordinates(grid, num_views), persistent=False)

    @property
    def entity_dim(self) -> int:
        return self.queries.shape[1] + GEOM_PER_VIEW * self.num_views + self.cfg.motion_dim + 1

    def uses_prior(self, proposals: torch.Tensor | None, lambda_seg: float | None) -> bool:
        lam = self.cfg.lambda_seg if lambda_seg is None else float(lambda_seg)
        return proposals is not None and lam != 0.0

    def sample_dropout(self, rows: int, num_proposals: int, device=None) -> tuple[torch.Tensor, ...]:
        """The three training dropouts for ``rows`` frames with ``num_proposals`` (= V * Pn) proposals each:
        keep the proposal set (rows, 1), keep each proposal (rows, Pt), keep the bias (rows, 1, 1, 1); bool.
        Drawn in one place so a caller that splits the frames over several calls can draw them once
        for all frames (same random stream as one call) and hand each call its rows."""
        keep_set = torch.rand(rows, 1, device=device) >= self.cfg.drop_proposal_set
        keep_one = torch.rand(rows, num_proposals, device=device) >= self.cfg.drop_proposal
        keep_bias = torch.rand(rows, 1, 1, 1, device=device) >= self.cfg.drop_bias
        return keep_set, keep_one, keep_bias

    def geometry(self, attention: torch.Tensor) -> torch.Tensor:
        """attention (B, N, V*P) -> per-view centre, spread, mass (B, N, 5V)."""
        a = rearrange(attention, "b n (v p) -> b n v p", v=self.num_views)
        xy = rearrange(self.coords, "(v p) c -> v p c", v=self.num_views)
        mass = a.sum(-1, keepdim=True)
        w = a / mass.clamp_min(1e-6)
        centre = torch.einsum("bnvp,vpc->bnvc", w, xy)
        var = torch.einsum("bnvp,bnvpc->bnvc", w, (xy[None, None] - centre[..., None, :]) ** 2)
        g = torch.cat([centre, var.clamp_min(1e-8).sqrt(), mass], dim=-1)
        return rearrange(g, "b n v c -> b n (v c)")

    def forward(
        self,
        tokens: torch.Tensor,
        diff: torch.Tensor,
        proposals: torch.Tensor | None = None,
        proposal_mask: torch.Tensor | None = None,
        lambda_seg: float | None = None,
        dropout: tuple[torch.Tensor, ...] | None = None,
    ) -> SoftEntities:
        """dropout: this call's rows of ``sample_dropout`` (training with proposals; drawn here when None)."""
        b = tokens.shape[0]
        lam = self.cfg.lambda_seg if lambda_seg is None else float(lambda_seg)
        use_prior = self.uses_prior(proposals, lambda_seg)
        if use_prior:
            aff = self.mask_prior.patch_affinities(proposals)
            pmask = (
                torch.ones(aff.shape[:2], dtype=torch.bool, device=aff.device)
                if proposal_mask is None
                else rearrange(proposal_mask.bool(), "b v n -> b (v n)")
            )
            lam_b = torch.full((b, 1, 1, 1), lam, device=tokens.device, dtype=tokens.dtype)
            if self.training:
                keep_set, keep_one, keep_bias = dropout or self.sample_dropout(b, pmask.shape[1], tokens.device)
                pmask = pmask & keep_set & keep_one
                lam_b = lam_b * keep_bias
        q = self.queries.expand(b, -1, -1)
        weights = None
        normed = self.iterations[0].normalize(tokens)  # the iterations' norm_kv differ only in their affine part
        for i, it in enumerate(self.iterations):
            bias = None
            if use_prior:
                bias = lam_b * rearrange(self.mask_prior(q, tokens, aff, pmask), "b n i -> b 1 n i")
            q, weights = it(q, tokens, bias=bias, return_weights=i == len(self.iterations) - 1, normed=normed)
        appearance = self.out_norm(q)
        return SoftEntities(
            appearance=appearance,
            geometry=self.geometry(weights),
            motion=self.motion(torch.einsum("bni,bid->bnd", weights, diff)),
            confidence=torch.sigmoid(self.confidence(q)),
            attention=weights,
        )
