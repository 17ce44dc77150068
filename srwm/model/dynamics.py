"""Action encoder and gated state dynamics over J ordered segments (paper §4.5, eq. gated-dynamics).

    dz_j^r = D^r(Z_{j-1}, E_a(A_j), l),    z_j^r = z_{j-1}^r + sigmoid(g_j^r) * dz_j^r

The same module serves the role state (typed tokens: separately parameterised
per-role update and gate) and the instance-slot baselines (untyped, shared
weights, so slot order does not matter).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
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

    def step(self, z, action_token, instruction=None, instruction_mask=None, instruction_kv=None):
        """One boundary: z (B, S, D), action_token (B, 1, D) -> (z_next, gate).

        ``instruction_kv``: per block, ``cross_attn.project_kv(instruction)`` (``forward`` computes it
        once for all J steps: the context is [action token, instruction] and its keys/values are per
        token, so only the action token's are new at each step)."""
        ctx, ctx_mask = action_token, None
        if instruction is not None:
            ctx = torch.cat([action_token, instruction], dim=1)
            if instruction_mask is not None:
                ones = torch.ones(z.shape[0], 1, dtype=torch.bool, device=z.device)
                ctx_mask = torch.cat([ones, instruction_mask], dim=1)
        h = z + self.type_embed if self.typed else z
        for i, blk in enumerate(self.blocks):
            kv = None
            if instruction_kv is not None:
                ka, va = blk.cross_attn.project_kv(action_token)
                ki, vi = instruction_kv[i]
                kv = (torch.cat([ka, ki], dim=2), torch.cat([va, vi], dim=2))
            h = blk(h, context=ctx, context_mask=ctx_mask, context_kv=kv)
        h = self.norm(h)
        gate = torch.sigmoid(self.gate(h))
        return z + gate * self.delta(h), gate

    def forward(self, z0, action_tokens, instruction=None, instruction_mask=None) -> DynamicsOutput:
        z, states, gates = z0, [], []
        kv = None if instruction is None else [blk.cross_attn.project_kv(instruction) for blk in self.blocks]
        for j in range(action_tokens.shape[1]):
            z, g = self.step(z, action_tokens[:, j : j + 1], instruction, instruction_mask, kv)
            states.append(z)
            gates.append(g)
        return DynamicsOutput(states=torch.stack(states, 1), gates=torch.stack(gates, 1))
