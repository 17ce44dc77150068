"""Semantic transition heads at every segment boundary (paper §4.6).

Decoded from the state tokens of each boundary through learned readout
queries (one per head group), so the same heads serve role states (typed
tokens), instance slots (exchangeable) and the monolithic LeWM latent (S = 1):
"only the state construction changes". Per-leaf heads read leaf embeddings
that L_max learned leaf queries pool from the instruction tokens.

Outputs are logits; boundary index 0 is the current state Z_t.
"""

from __future__ import annotations

import torch
from einops import rearrange, repeat
from torch import nn

from .config import HeadsConfig
from .layers import MLP, Attention

GROUPS = ("contact", "leaf", "phase", "fixture")


class LeafContext(nn.Module):
    """Instruction tokens (B, L, D) -> leaf embeddings (B, L_max, D); learned queries alone without instruction."""

    def __init__(self, dim: int, heads: int, max_leaves: int, use_instruction: bool):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(max_leaves, dim) * 0.02)
        self.use_instruction = use_instruction
        if use_instruction:
            self.norm = nn.LayerNorm(dim)
            self.attn = Attention(dim, heads)

    def forward(self, batch: int, instruction=None, instruction_mask=None) -> torch.Tensor:
        q = self.queries.expand(batch, -1, -1)
        if self.use_instruction:
            q = q + self.attn(q, self.norm(instruction), key_mask=instruction_mask)
        return q


class SemanticHeads(nn.Module):
    """states (B, M, S, D) [+ leaf context (B, L_max, D)] -> dict of logits.

    contact, grasp, conjunction: (B, M); establish, preserve: (B, M, L_max);
    phase: (B, M, num_phases); phase_valid: (B, M-1) (transition into boundary j >= 1);
    fixture_state, fixture_joint: (B, M, F); stage: (B, M, stage_dim) (selector context).
    """

    def __init__(
        self,
        cfg: HeadsConfig,
        dim: int,
        num_types: int | None,
        max_leaves: int,
        max_fixtures: int,
        num_phases: int,
        use_instruction: bool,
    ):
        super().__init__()
        self.type_embed = nn.Parameter(torch.randn(num_types, dim) * 0.02) if num_types else None
        self.leaf_context = LeafContext(dim, cfg.readout_heads, max_leaves, use_instruction)
        self.readout_queries = nn.Parameter(torch.randn(len(GROUPS), dim) * 0.02)
        self.norm = nn.LayerNorm(dim)
        self.readout = Attention(dim, cfg.readout_heads)
        h = cfg.hidden
        self.contact = MLP(dim, h, 2)
        self.establish = MLP(2 * dim, h, 1)
        self.preserve = MLP(2 * dim, h, 1)
        self.conjunction = MLP(dim, h, 1)
        self.phase = MLP(dim, h, num_phases)
        self.phase_valid = MLP(2 * dim, h, 1)
        self.stage = nn.Linear(dim, cfg.stage_dim)
        self.fixture_state = MLP(dim, h, max_fixtures)
        self.fixture_joint = MLP(dim, h, max_fixtures)

    def forward(self, states: torch.Tensor, leaves: torch.Tensor) -> dict[str, torch.Tensor]:
        b, m = states.shape[:2]
        x = rearrange(states, "b m s d -> (b m) s d")
        if self.type_embed is not None:
            x = x + self.type_embed
        q = self.readout_queries.expand(x.shape[0], -1, -1)
        r = q + self.readout(q, self.norm(x))  # (BM, 4, D)
        r_contact, r_leaf, r_phase, r_fix = r.unbind(1)
        leaf = repeat(leaves, "b l d -> (b m) l d", m=m)
        leaf_in = torch.cat([repeat(r_leaf, "n d -> n l d", l=leaf.shape[1]), leaf], dim=-1)
        cg = self.contact(r_contact)
        r_phase_m = rearrange(r_phase, "(b m) d -> b m d", b=b)
        out = {
            "contact": cg[:, 0],
            "grasp": cg[:, 1],
            "establish": self.establish(leaf_in)[..., 0],
            "preserve": self.preserve(leaf_in)[..., 0],
            "conjunction": self.conjunction(r_leaf)[:, 0],
            "phase": self.phase(r_phase),
            "stage": self.stage(r_phase),
            "fixture_state": self.fixture_state(r_fix),
            "fixture_joint": self.fixture_joint(r_fix),
        }
        out = {k: rearrange(v, "(b m) ... -> b m ...", b=b) for k, v in out.items()}
        pairs = torch.cat([r_phase_m[:, :-1], r_phase_m[:, 1:]], dim=-1)
        out["phase_valid"] = self.phase_valid(pairs)[..., 0]
        return out
