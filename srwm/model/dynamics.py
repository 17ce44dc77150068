"""Action encoder and gated state dynamics over J ordered segments (paper §4.5, eq. gated-dynamics).

    dz_j^r = D^r(Z_{j-1}, E_a(A_j), l),    z_j^r = z_{j-1}^r + sigmoid(g_j^r) * dz_j^r

The same module serves the role state (typed tokens: separately parameterised
per-role update and gate) and the instance-slot baselines (untyped, shared
weights, so slot order does not matter).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from .config import DynamicsConfig
from .layers import MLP, Block, RoleLinear


class ActionEncoder(nn.Module):
    """(B, H, A) chunk -> (B, J, D) segment tokens; causal over segments, so token j sees segments <= j."""

    def __init__(self, cfg: DynamicsConfig, dim: int, action_dim: int, segment_len: int, num_segments: int):
        super().__init__()
        self.num_segments = num_segments
        self.embed = MLP(segment_len * action_dim, 2 * dim, dim)
        self.segment_embed = nn.Parameter(torch.randn(1, num_segments, dim) * 0.02)
        self.blocks = nn.ModuleList([Block(dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.action_encoder_depth)])
        self.norm = nn.LayerNorm(dim)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        x = rearrange(actions, "b (j s) a -> b j (s a)", j=self.num_segments)
        x = self.embed(x) + self.segment_embed
        for blk in self.blocks:
            x = blk(x, causal=True)
        return self.norm(x)


@dataclass
class DynamicsOutput:
    states: torch.Tensor  # (B, J, S, D) predicted state at every segment boundary
    gates: torch.Tensor  # (B, J, S, D) sigmoid(g) actually applied


class GatedStateDynamics(nn.Module):
    """Z_t (B, S, D), action tokens (B, J, D), instruction (B, L, D) -> DynamicsOutput.

    Each step alternates inter-token self-attention with cross-attention to the
    current segment's action token (and the instruction tokens when given).
    ``num_types`` = S for typed roles, None for exchangeable slots.
    """

    def __init__(self, cfg: DynamicsConfig, dim: int, num_types: int | None):
        super().__init__()
        self.typed = num_types is not None
        if self.typed:
            self.type_embed = nn.Parameter(torch.randn(num_types, dim) * 0.02)
            self.delta = RoleLinear(num_types, dim, dim)
            self.gate = RoleLinear(num_types, dim, dim)
            nn.init.normal_(self.gate.weight, std=0.02)
            nn.init.constant_(self.gate.bias, cfg.gate_bias_init)
        else:
            self.delta = nn.Linear(dim, dim)
            self.gate = nn.Linear(dim, dim)
            nn.init.normal_(self.gate.weight, std=0.02)
            nn.init.constant_(self.gate.bias, cfg.gate_bias_init)
        self.blocks = nn.ModuleList([Block(dim, cfg.heads, cfg.mlp_ratio, cross=True) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(dim)

    def _update_weights(self):
        """The gate and update maps fused into one (their inputs are the same h): typed
        (S, D, 2D) + (S, 2D), else (2D, D) + (2D,); gate first."""
        cat = -1 if self.typed else 0
        return torch.cat([self.gate.weight, self.delta.weight], cat), torch.cat([self.gate.bias, self.delta.bias], -1)

    def step(self, z, context_kv, context_mask=None, update_weights=None):
        """One boundary: z (B, S, D) -> (z_next, gate).

        ``context_kv``: per block, the cross-attention keys/values (B, h, Nc, d) of this step's
        context [action token, instruction tokens]; ``context_mask`` (B, Nc) bool;
        ``update_weights``: ``_update_weights()`` (``forward`` computes all three once for the J steps)."""
        h = z + self.type_embed if self.typed else z
        for blk, kv in zip(self.blocks, context_kv):
            h = blk(h, context_mask=context_mask, context_kv=kv)
        h = self.norm(h)
        w, b = self._update_weights() if update_weights is None else update_weights
        gd = (torch.einsum("bsi,sio->bso", h, w) if self.typed else F.linear(h, w)) + b
        gate_logit, delta = gd.chunk(2, dim=-1)
        gate = torch.sigmoid(gate_logit)
        return z + gate * delta, gate

    def forward(self, z0, action_tokens, instruction=None, instruction_mask=None) -> DynamicsOutput:
        """Everything that does not depend on z is computed once for the J steps: keys and values
        are per context token, so the instruction's are shared and each step only selects its
        action token's; the context mask; the fused gate/update weights."""
        z, states, gates = z0, [], []
        akv = [blk.cross_attn.project_kv(action_tokens) for blk in self.blocks]  # each (B, h, J, d)
        ikv = None if instruction is None else [blk.cross_attn.project_kv(instruction) for blk in self.blocks]
        mask = None
        if instruction is not None and instruction_mask is not None:
            ones = torch.ones(z0.shape[0], 1, dtype=torch.bool, device=z0.device)
            mask = torch.cat([ones, instruction_mask.bool()], dim=1)
        weights = self._update_weights()
        for j in range(action_tokens.shape[1]):
            kv = [(ka[:, :, j : j + 1], va[:, :, j : j + 1]) for ka, va in akv]
            if ikv is not None:
                kv = [(torch.cat([ka, ki], dim=2), torch.cat([va, vi], dim=2)) for (ka, va), (ki, vi) in zip(kv, ikv)]
            z, g = self.step(z, kv, mask, weights)
            states.append(z)
            gates.append(g)
        return DynamicsOutput(states=torch.stack(states, 1), gates=torch.stack(gates, 1))
