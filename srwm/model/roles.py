"""Task-conditioned role binding (paper §4.4, eq. binding).

Five separately parameterised, non-exchangeable queries bind exchangeable soft
entities: b_{r,n} = softmax_n(q_r . k(e_n) / sqrt(d) + u_r . g_n), z_r = sum_n b_{r,n} v(e_n).

* gripper: query from proprioception;
* target / goal: queries pooled from the instruction tokens (separate pools); in
  multi-leaf tasks they also follow the active goal leaf: each frame's global
  latent attends over the task's real leaf embeddings (padded leaves masked) and
  the attended leaf is added to the query, so "put A in B, then C on D" can move
  the target from A to C as the scene progresses;
* relation: query from gripper-target and target-goal interaction features
  (role states and bound geometries);
* phase: query from the role history over the last ``history`` frames.

Every role is a sum over entities, so permuting entities leaves roles unchanged.

Deliberate departure from eq. (binding): the role state is
z_r = sum_n b_{r,n} v(e_n) + W_r q_r, i.e. the binding readout plus a per-role
projection of the query. Relation and phase are "abstract rather than physical
slots" whose content is the interaction features / the role history carried by
their queries, and the gripper state must carry proprioception (pose, aperture);
a pure entity readout would drop all three. b_{r,n} itself is exactly eq. (binding).

With ``norm_states`` (``ModelConfig.role_norm``, on in both presets) each z_r is
LayerNormed per role and so are the relation features: without it the states' scale
is unbounded and the products zg * zt, zt * zo square it, a feedback loop that
diverged the cpu SR-WM (role states 1e4x, FM error 1e8x) after ~2,400 steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from einops import rearrange, repeat
from torch import nn

from .config import ROLES
from .entities import SoftEntities
from .layers import MLP, Attention, AttentionPool


@dataclass
class RoleState:
    tokens: torch.Tensor  # (B, T, R, D)
    binding: torch.Tensor  # (B, T, R, N) binding weights, rows sum to 1
    geometry: torch.Tensor  # (B, T, R, 5V) binding-weighted entity geometry
    patch_attention: torch.Tensor  # (B, T, R, V*P) role attention over patches (b @ entity attention)
    active_leaf: torch.Tensor | None = None  # (B, T, L) leaf attention of the target/goal queries


class RoleBinder(nn.Module):
    """(entities (B, T, N, ...), instruction (B, L, D), proprio (B, T, S)) -> RoleState with R = len(roles)."""

    def __init__(
        self,
        dim: int,
        entity_dim: int,
        geom_dim: int,
        state_dim: int,
        heads: int,
        history: int,
        roles: tuple[str, ...] = ROLES,
        norm_states: bool = False,
    ):
        super().__init__()
        unknown = set(roles) - set(ROLES)
        if unknown:
            raise ValueError(f"unknown roles {sorted(unknown)}")
        self.roles = tuple(r for r in ROLES if r in roles)
        self.dim = dim
        self.history = history
        self.norm_e = nn.LayerNorm(entity_dim)
        self.to_k = nn.Linear(entity_dim, dim)
        self.to_v = nn.Linear(entity_dim, dim)
        self.base = nn.ParameterDict({r: nn.Parameter(torch.randn(dim) * 0.02) for r in self.roles})
        self.geom_bias = nn.ParameterDict({r: nn.Parameter(torch.zeros(geom_dim)) for r in self.roles})
        self.out = nn.ModuleDict({r: nn.Linear(dim, dim) for r in self.roles})
        # ModelConfig.role_norm: bounded role states (the relation features multiply them)
        self.state_norm = nn.ModuleDict({r: nn.LayerNorm(dim) for r in self.roles}) if norm_states else None
        if "gripper" in self.roles:
            self.proprio = MLP(state_dim, dim, dim)
        for r in ("target", "goal"):
            if r in self.roles:
                self.add_module(f"{r}_pool", AttentionPool(dim, heads))
                self.add_module(f"{r}_query", MLP(dim, dim, dim))
        if "target" in self.roles or "goal" in self.roles:
            # active-leaf readout: the frame latent queries the leaf embeddings; per-role output
            # projections start at zero so an untrained binder equals the instruction-only query
            self.leaf_norm = nn.LayerNorm(dim)
            self.leaf_frame = nn.Linear(dim, dim)
            self.leaf_key = nn.Linear(dim, dim)
            self.leaf_out = nn.ModuleDict({r: nn.Linear(dim, dim) for r in ("target", "goal") if r in self.roles})
            for lin in self.leaf_out.values():
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
        if "relation" in self.roles:
            self.relation_query = MLP(4 * dim + 2 * geom_dim, 2 * dim, dim)
            self.relation_norm = nn.LayerNorm(4 * dim + 2 * geom_dim) if norm_states else None
        if "phase" in self.roles:
            hist_roles = [r for r in self.roles if r != "phase"]
            self.history_role_embed = nn.Parameter(torch.randn(len(hist_roles), dim) * 0.02)
            self.history_age_bias = nn.Parameter(torch.zeros(history))
            self.history_norm = nn.LayerNorm(dim)
            self.history_attn = Attention(dim, heads)
            self.phase_query = MLP(dim, dim, dim)

    def _bind(self, roles, q, k, v, geom):
        """Eq. (binding) for roles whose queries are ready, in one batch: q (n, R', D), k / v
        (n, N, D), geom (n, N, G) -> role states (n, R', D) and binding weights (n, R', N)."""
        u = torch.stack([self.geom_bias[r] for r in roles], dim=-1)  # (G, R')
        logits = torch.baddbmm(torch.matmul(geom, u).transpose(1, 2), q, k.transpose(1, 2), alpha=self.dim**-0.5)
        b = logits.softmax(-1)
        z = torch.bmm(b, v)
        zs = []
        for i, r in enumerate(roles):  # separately parameterised per role (parameter names kept)
            zr = z[:, i] + self.out[r](q[:, i])
            zs.append(zr if self.state_norm is None else self.state_norm[r](zr))
        return torch.stack(zs, dim=1), b

    def _phase_history(self, hist: torch.Tensor) -> torch.Tensor:
        """hist (B, T, R', D) -> per-frame aggregate of the last ``history`` frames (B, T, D)."""
        b, t, r, _ = hist.shape
        w = self.history
        keys = hist + self.history_role_embed[None, None]
        keys = rearrange(self.history_norm(keys), "b t r d -> b (t r) d")
        q = repeat(self.base["phase"], "d -> b t d", b=b, t=t)
        s = torch.arange(t, device=hist.device)
        src = repeat(s, "t -> (t r)", r=r)
        age = s[:, None] - src[None, :]  # (T, T*R'): how many frames back each key is
        allowed = (age >= 0) & (age < w)
        bias = self.history_age_bias[age.clamp(0, w - 1)].masked_fill(~allowed, float("-inf"))
        return q + self.history_attn(q, keys, bias=bias[None, None])

    def _active_leaf(self, leaves, leaf_mask, frame_context, pooled):
        """leaves (B, L, D), leaf_mask (B, L) bool or None, frame_context (B, T, D), pooled (B, D)
        -> attended leaf (B, T, D) and weights (B, T, L) over the real leaves."""
        q = self.leaf_frame(self.leaf_norm(frame_context + pooled[:, None]))
        logits = torch.bmm(q, self.leaf_key(leaves).transpose(1, 2)) * self.dim**-0.5  # (B, T, L)
        if leaf_mask is not None:
            m = leaf_mask.bool()
            m = torch.where(m.any(-1, keepdim=True), m, torch.ones_like(m))  # no real leaf: attend to all
            logits = logits.masked_fill(~m[:, None], float("-inf"))
        w = logits.softmax(-1)
        return torch.bmm(w, leaves), w

    def forward(
        self,
        entities: SoftEntities,
        proprio: torch.Tensor,
        instruction: torch.Tensor | None = None,
        instruction_mask: torch.Tensor | None = None,
        leaves: torch.Tensor | None = None,
        leaf_mask: torch.Tensor | None = None,
        frame_context: torch.Tensor | None = None,
    ) -> RoleState:
        """leaves (B, L, D) leaf embeddings, leaf_mask (B, L) and frame_context (B, T, D) (the frame's
        global latent) are optional: with them the target/goal queries follow the active leaf."""
        b, t = proprio.shape[:2]
        flat = entities.map(lambda x: rearrange(x, "b t n d -> (b t) n d"))
        e = self.norm_e(flat.vector)
        k, v = self.to_k(e), self.to_v(e)
        geom, att = flat.geometry, flat.attention
        bt = k.shape[0]
        # the roles are bound in three batches: gripper / target / goal (queries from proprioception
        # and the instruction), then relation (reads their states), then phase (reads all four)
        first = [r for r in ("gripper", "target", "goal") if r in self.roles]
        queries = []
        active = None
        if "gripper" in self.roles:
            queries.append(self.base["gripper"] + self.proprio(rearrange(proprio, "b t s -> (b t) s")))
        for r in ("target", "goal"):
            if r in self.roles:
                pooled = getattr(self, f"{r}_pool")(instruction, instruction_mask)[:, 0]
                q = self.base[r] + getattr(self, f"{r}_query")(pooled)
                q = repeat(q, "b d -> (b t) d", t=t)
                if leaves is not None and frame_context is not None:
                    leaf, active = self._active_leaf(leaves, leaf_mask, frame_context, pooled)
                    q = q + rearrange(self.leaf_out[r](leaf), "b t d -> (b t) d")
                queries.append(q)
        states, binds = [], []
        if first:
            z1, b1 = self._bind(first, torch.stack(queries, dim=1), k, v, geom)
            states.append(z1)
            binds.append(b1)
        if "relation" in self.roles:
            g1 = torch.bmm(b1, geom)  # (BT, R1, G) bound geometry of the first roles
            zero_d = k.new_zeros(bt, self.dim)
            zero_g = k.new_zeros(bt, geom.shape[-1])
            zg, zt, zo = (z1[:, first.index(r)] if r in first else zero_d for r in ("gripper", "target", "goal"))
            gg, gt, go = (g1[:, first.index(r)] if r in first else zero_g for r in ("gripper", "target", "goal"))
            feats = torch.cat([zg * zt, zt * zo, zg - zt, zt - zo, gg - gt, gt - go], dim=-1)
            if self.relation_norm is not None:
                feats = self.relation_norm(feats)
            q = self.base["relation"] + self.relation_query(feats)
            zr, br = self._bind(["relation"], q[:, None], k, v, geom)
            states.append(zr)
            binds.append(br)
        if "phase" in self.roles:
            hist = rearrange(torch.cat(states, dim=1), "(b t) r d -> b t r d", b=b)
            q = rearrange(self.phase_query(self._phase_history(hist)), "b t d -> (b t) d") + self.base["phase"]
            zp, bp = self._bind(["phase"], q[:, None], k, v, geom)
            states.append(zp)
            binds.append(bp)
        binding = torch.cat(binds, dim=1)  # (BT, R, N), roles in ``self.roles`` order
        stack = (torch.cat(states, dim=1), binding, torch.bmm(binding, geom), torch.bmm(binding, att))
        tokens, binding, geometry, patch = (rearrange(x, "(b t) r d -> b t r d", b=b) for x in stack)
        return RoleState(tokens=tokens, binding=binding, geometry=geometry, patch_attention=patch, active_leaf=active)
