"""The state constructions of the variants (see ``world_model``): role states, instance slots, the LeWM latent."""

from __future__ import annotations

import dataclasses

import torch
from einops import rearrange, repeat
from torch import nn

from .config import ROLES, ModelConfig
from .dynamics import ActionEncoder, GatedStateDynamics
from .backbone import BackboneOutput
from .entities import GEOM_PER_VIEW, SoftEntities
from .roles import RoleBinder
from .world_model import FrameStates, WorldModel


class RoleStateModel(WorldModel):
    """SR-WM: soft entities bound to (a subset of) the five roles; typed gated role dynamics."""

    def __init__(self, config: ModelConfig, roles: tuple[str, ...] = ROLES, variant: str = "srwm"):
        self.role_names = tuple(r for r in ROLES if r in roles)
        super().__init__(config, num_state_types=len(self.role_names))
        self.variant = variant
        d, bc = self._init_entity_encoder(config)
        self.binder = RoleBinder(
            d,
            self.entities.entity_dim,
            GEOM_PER_VIEW * bc.num_views,
            config.state_dim,
            config.entity.heads,
            config.history,
            self.role_names,
            norm_states=config.role_norm,
        )
        self.role_embed = nn.Parameter(torch.randn(len(self.role_names), d) * 0.02)
        self.action_encoder = ActionEncoder(config.dynamics, d, config.action_dim, config.segment_len, config.num_segments)
        self.dynamics = GatedStateDynamics(config.dynamics, d, len(self.role_names))

    def soft_entities(self, bb: BackboneOutput, proposals, proposal_mask, lambda_seg, grad_frames: int | None = None) -> SoftEntities:
        """-> SoftEntities with leading dims (B, T); with grad_frames = n < T the frames from n on
        are computed under ``no_grad`` (see ``WorldModel.frame_states``), with the same values."""
        b, t = bb.patch_tokens.shape[:2]
        flat = lambda x: None if x is None else rearrange(x, "b t ... -> (b t) ...")  # noqa: E731
        if grad_frames is None or grad_frames >= t:
            tokens, diff = self.augment(self.patch_proj(bb.patch_tokens))
            ents = self.entities(flat(tokens), flat(diff), flat(proposals), flat(proposal_mask), lambda_seg)
            return ents.map(lambda x: rearrange(x, "(b t) ... -> b t ...", b=b))
        n = grad_frames
        dropout = None
        if self.training and self.entities.uses_prior(proposals, lambda_seg):
            # one draw for all T frames in (b t) order, as a single call would make it
            pt = proposals.shape[2] * proposals.shape[3]
            dropout = [rearrange(x, "(b t) ... -> b t ...", b=b) for x in self.entities.sample_dropout(b * t, pt, proposals.device)]
        part = lambda x, s: None if x is None else x[:, s]  # noqa: E731
        parts = []
        for s, grad in ((slice(0, n), True), (slice(n, t), False)):
            with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
                # the temporal difference of frame n needs frame n - 1
                prev = None if grad else self.patch_proj(bb.patch_tokens[:, n - 1])
                tokens, diff = self.augment(self.patch_proj(bb.patch_tokens[:, s]), prev)
                drop = None if dropout is None else tuple(flat(x[:, s]) for x in dropout)
                ents = self.entities(flat(tokens), flat(diff), flat(part(proposals, s)), flat(part(proposal_mask, s)), lambda_seg, drop)
                parts.append(ents.map(lambda x: rearrange(x, "(b t) ... -> b t ...", b=b)))
        return SoftEntities(*(torch.cat([getattr(p, f) for p in parts], dim=1) for f in SoftEntities.__dataclass_fields__))

    def frame_states(self, bb, state, instruction, instruction_mask, proposals, proposal_mask, lambda_seg, leaf_mask=None, grad_frames=None):
        t = state.shape[1]
        n = t if grad_frames is None else min(grad_frames, t)
        ents = self.soft_entities(bb, proposals, proposal_mask, lambda_seg, n)
        leaves = frame_ctx = None
        if instruction is not None and ("target" in self.role_names or "goal" in self.role_names):
            leaves = self.heads.leaf_context(state.shape[0], instruction, instruction_mask)
            frame_ctx = self.latent_to_model(bb.latent)
        # one binder call over all frames: its ops are many and small, so a second no-graph call for
        # the target frames would cost more than the backward it saves (unlike the entity encoder)
        roles = self.binder(ents, state, instruction, instruction_mask, leaves, leaf_mask, frame_ctx)
        extras = {
            "binding": roles.binding,
            "role_geometry": roles.geometry,
            "role_patch_attention": roles.patch_attention,
            "entity_confidence": ents.confidence[..., 0],
        }
        if roles.active_leaf is not None:
            extras["active_leaf"] = roles.active_leaf
        return FrameStates(tokens=roles.tokens, extras=extras, leaves=leaves)

    def state_condition(self, z, history_latents):
        return z + self.role_embed

    def predict_states(self, enc, z0, actions):
        out = self.dynamics(z0, self.action_encoder(actions), enc.instruction, enc.instruction_mask)
        return out.states, out.gates


class SlotStateModel(WorldModel):
    """Instance-slot baselines: the soft entities themselves are the (exchangeable) state.

    As in every variant, the instruction conditions the FM head and the semantic heads
    (the downstream FM / selector structure is held fixed, paper appendix
    "Representation Comparisons"); only the state construction changes. With
    ``state_instruction`` (Table 5 "instance slots + instruction") a global
    instruction token (the encoder's CLS summary) is appended to the slots and the
    slot dynamics cross-attend to the instruction; without it (Table 5 "five
    instance slots", Table 1 "instance slots + FM") the state and its dynamics see
    the image evidence and the actions only, like the LeWM latent baseline.
    """

    def __init__(
        self,
        config: ModelConfig,
        num_slots: int | None = None,
        state_instruction: bool = False,
        variant: str = "instance_slots_fm",
    ):
        if num_slots is not None:
            config = dataclasses.replace(config, entity=dataclasses.replace(config.entity, num_entities=num_slots))
        super().__init__(config, num_state_types=None)
        self.variant = variant
        self.state_instruction = state_instruction
        d, bc = self._init_entity_encoder(config)
        self.slot_proj = nn.Sequential(nn.LayerNorm(self.entities.entity_dim), nn.Linear(self.entities.entity_dim, d))
        if state_instruction:
            self.instruction_slot = nn.Linear(d, d)
            self.instruction_slot_embed = nn.Parameter(torch.randn(d) * 0.02)
        self.action_encoder = ActionEncoder(config.dynamics, d, config.action_dim, config.segment_len, config.num_segments)
        self.dynamics = GatedStateDynamics(config.dynamics, d, None)

    soft_entities = RoleStateModel.soft_entities

    def frame_states(self, bb, state, instruction, instruction_mask, proposals, proposal_mask, lambda_seg, leaf_mask=None, grad_frames=None):
        """-> tokens (B, T, N, D), or (B, T, N + 1, D) with the instruction token last."""
        t = state.shape[1]
        n = t if grad_frames is None else min(grad_frames, t)
        ents = self.soft_entities(bb, proposals, proposal_mask, lambda_seg, n)
        vec = ents.vector
        tokens = self.slot_proj(vec[:, :n])
        if n < t:
            with torch.no_grad():  # the no-graph target frames (see WorldModel.frame_states)
                target = self.slot_proj(vec[:, n:])
            tokens = torch.cat([tokens, target], dim=1)
        if self.state_instruction:
            tok = self.instruction_slot(instruction[:, 0]) + self.instruction_slot_embed  # (B, D)
            tokens = torch.cat([tokens, repeat(tok, "b d -> b t 1 d", t=tokens.shape[1])], dim=2)
        return FrameStates(tokens=tokens, extras={"entity_confidence": ents.confidence[:, :n, :, 0]})

    def predict_states(self, enc, z0, actions):
        instr, imask = (enc.instruction, enc.instruction_mask) if self.state_instruction else (None, None)
        out = self.dynamics(z0, self.action_encoder(actions), instr, imask)
        return out.states, out.gates


class LatentStateModel(WorldModel):
    """LeWM latent + FM baseline: the monolithic CLS latent, rolled out by the LeWM predictor."""

    variant = "lewm_fm"

    def __init__(self, config: ModelConfig):
        super().__init__(config, num_state_types=1)
        self.history_embed = nn.Parameter(torch.randn(config.history, config.d_model) * 0.02)

    def frame_states(self, bb, state, instruction, instruction_mask, proposals, proposal_mask, lambda_seg, leaf_mask=None, grad_frames=None):
        return FrameStates(tokens=self.latent_to_model(bb.latent)[:, :, None])  # the targets are LeWM's latents

    def state_condition(self, z, history_latents):
        h = self.latent_to_model(history_latents)
        return h + self.history_embed[-h.shape[1] :]

    def predict_states(self, enc, z0, actions):
        seg = rearrange(actions, "b (j s) a -> b j s a", j=self.config.num_segments)
        pred = self.backbone.predictor.rollout(enc.history_latents, enc.history_actions, self.backbone.action_embedder(seg))
        return self.latent_to_model(pred)[:, :, None], None
