"""SR-WM and the baselines as one composition: backbone -> state -> dynamics -> heads -> selector, + FM head.

Every variant shares the LeWM backbone (and its objective), the FM action head,
the semantic heads and the selector; only the state construction differs:

* ``RoleStateModel`` (``variants``): soft entities -> role binder -> typed gated dynamics (SR-WM and the
  Table 5 role rungs, which keep a subset of the five roles);
* ``SlotStateModel``: soft entities used directly as exchangeable instance slots
  (optionally with a global instruction token, Table 5 second rung);
* ``LatentStateModel``: the monolithic LeWM latent, rolled out by the LeWM predictor.

Inference per replan: ``encode`` -> ``generate`` (K candidates) -> ``score``
(rollout + heads + selector) -> ``repair`` if a violation is predicted.
``forward`` computes everything the eleven training losses need.

Normalisation lives inside the model: every public method takes and returns RAW
actions and proprioception; buffers set from the dataset's stats
(``set_norm_stats``, the ``TrainingWindows.norm_stats`` format) z-score them on the
way in and un-normalise generated chunks on the way out. The buffers are part of
the state dict, so a checkpoint carries them.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field

import torch
from einops import rearrange, repeat
from torch import nn

from .backbone import BackboneOutput, LeWMBackbone
from .config import ModelConfig
from .entities import PatchTokenAugmenter, SoftEntityEncoder
from .flow_matching import FlowMatchingHead
from .heads import SemanticHeads
from srwm.inputs import ModelInputs
from .instruction import InstructionEncoder
from .selector import StageAwareSelector

#: smallest std used to normalise (a constant dimension, e.g. an unused gripper joint, stays finite)
MIN_STD = 1e-2


@dataclass
class FrameStates:
    tokens: torch.Tensor  # (B, T, S, D) state tokens per frame
    extras: dict = field(default_factory=dict)  # per-frame diagnostics, leading dims (B, T') (T' = the gradient frames)
    leaves: torch.Tensor | None = None  # (B, L_max, D) leaf embeddings when the variant computed them


@dataclass
class Encoding:
    """Everything a replan needs about the current observation."""

    z: torch.Tensor  # (B, S, D) state Z_t
    cond: torch.Tensor  # (B, Nc, D) FM condition tokens (state + instruction)
    cond_mask: torch.Tensor  # (B, Nc) bool
    leaves: torch.Tensor  # (B, L_max, D) leaf embeddings for the per-leaf heads
    instruction: torch.Tensor | None  # (B, L, D)
    instruction_mask: torch.Tensor | None  # (B, L)
    history_latents: torch.Tensor  # (B, T, D) LeWM latents of the history
    history_actions: torch.Tensor  # (B, T-1, D) embedded past segments
    extras: dict = field(default_factory=dict)

    def expand(self, k: int) -> "Encoding":
        """Repeat every per-sample tensor K times: leading B -> B*K (candidate-major within a sample)."""

        def rep(x):
            return None if x is None else repeat(x, "b ... -> (b k) ...", k=k)

        return dataclasses.replace(
            self,
            **{f.name: rep(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "extras"},
            extras={},
        )


class WorldModel(nn.Module, abc.ABC):
    """Shared skeleton; subclasses implement ``frame_states``, ``predict_states``, ``state_condition``."""

    variant: str = "base"

    def __init__(self, config: ModelConfig, num_state_types: int | None):
        super().__init__()
        self.config = config
        d = config.d_model
        bc = config.backbone
        self.backbone = LeWMBackbone(bc, config.segment_len, config.action_dim)
        self.latent_to_model = nn.Identity() if bc.embed_dim == d else nn.Linear(bc.embed_dim, d)
        self.instruction = InstructionEncoder(config.instruction, d)
        self.instruction_type = nn.Parameter(torch.zeros(d))
        self.heads = SemanticHeads(
            config.heads, d, num_state_types, config.max_leaves, config.max_fixtures, config.num_phases, True
        )
        self.selector = StageAwareSelector(
            config.heads, config.num_segments, config.max_leaves, config.max_fixtures, config.num_phases
        )
        self.fm_head = FlowMatchingHead(config.flow, config.action_dim, config.chunk_len, d)
        # identity until set_norm_stats: raw == normalised
        self.register_buffer("action_mean", torch.zeros(config.action_dim))
        self.register_buffer("action_std", torch.ones(config.action_dim))
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))

    # ---- normalisation -------------------------------------------------------------------------
    def set_norm_stats(self, stats: dict) -> None:
        """stats: {"action": {"mean", "std", ...}, "observation.state": {...}} (lists of floats)."""
        for key, prefix, dim in (("action", "action", self.config.action_dim), ("observation.state", "state", self.config.state_dim)):
            if key not in stats:
                raise ValueError(f"norm stats lack {key!r} (have {sorted(stats)})")
            for stat in ("mean", "std"):
                v = torch.as_tensor(stats[key][stat], dtype=torch.float32).flatten()
                if v.numel() != dim:
                    raise ValueError(f"norm stats {key}.{stat} has {v.numel()} values, the model wants {dim}")
                if not bool(torch.isfinite(v).all()):
                    raise ValueError(f"norm stats {key}.{stat} are not finite: {v.tolist()}")
                buf = getattr(self, f"{prefix}_{stat}")
                buf.copy_(v.clamp_min(MIN_STD) if stat == "std" else v)

    def norm_stats(self) -> dict:
        """The mean/std buffers in the ``set_norm_stats`` format."""
        return {
            "action": {"mean": self.action_mean.tolist(), "std": self.action_std.tolist()},
            "observation.state": {"mean": self.state_mean.tolist(), "std": self.state_std.tolist()},
        }

    def normalize_actions(self, a: torch.Tensor | None) -> torch.Tensor | None:
        """(..., A) raw -> normalised."""
        return None if a is None else (a - self.action_mean.to(a.dtype)) / self.action_std.to(a.dtype)

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std.to(a.dtype) + self.action_mean.to(a.dtype)

    def normalize_state(self, x: torch.Tensor | None) -> torch.Tensor | None:
        return None if x is None else (x - self.state_mean.to(x.dtype)) / self.state_std.to(x.dtype)

    def _init_entity_encoder(self, config: ModelConfig):
        """Patch projection, token augmentation and soft entity encoder shared by the
        role and slot variants. -> (d_model, backbone config)."""
        d, bc = config.d_model, config.backbone
        grid = bc.image_size // bc.patch_size
        self.patch_proj = nn.Identity() if bc.embed_dim == d else nn.Linear(bc.embed_dim, d)
        self.augment = PatchTokenAugmenter(d, bc.num_views, grid)
        self.entities = SoftEntityEncoder(config.entity, d, bc.num_views, grid)
        return d, bc

    # ---- variant hooks -------------------------------------------------------------------------
    @abc.abstractmethod
    def frame_states(
        self, bb: BackboneOutput, inputs_state, instruction, instruction_mask, proposals, proposal_mask, lambda_seg,
        leaf_mask=None, grad_frames: int | None = None,
    ) -> FrameStates:
        """Per-frame state tokens of the variant (roles, slots or the monolithic latent);
        inputs_state is normalised proprioception (B, T, S), leaf_mask (B, L) the real goal leaves.

        grad_frames = n < T: only the first n frames need a graph (the training forward's history);
        the later ones are the dynamics' stop-gradient targets, so a variant may compute them under
        ``no_grad`` (same values, no backward over their rows) and give extras for the first n only."""

    @abc.abstractmethod
    def predict_states(self, enc: Encoding, z0: torch.Tensor, actions: torch.Tensor):
        """z0 (B', S, D), actions (B', H, A), enc already expanded to B' -> ((B', J, S, D), gates or None)."""

    def state_condition(self, z: torch.Tensor, history_latents: torch.Tensor) -> torch.Tensor:
        """State part of the FM condition: (B, S', D)."""
        return z

    # ---- encoding ------------------------------------------------------------------------------
    def encode_instruction(self, ids, mask):
        """ids, mask (B, L) -> tokens (B, L, D), mask (B, L) bool."""
        return self.instruction(ids, mask), mask.bool()

    def embed_past_actions(self, past_actions: torch.Tensor | None, b: int, t: int, like: torch.Tensor) -> torch.Tensor:
        """Raw (B, T-1, segment_len, A) or None (zeros after normalisation) -> (B, T-1, D_backbone)."""
        if past_actions is None:
            past = like.new_zeros(b, t - 1, self.config.segment_len, self.config.action_dim)
        else:
            past = self.normalize_actions(past_actions.to(like.dtype))
        return self.backbone.action_embedder(past)

    def _encoding(self, frames: FrameStates, latents, hist_act, instr, imask, t_index: int) -> Encoding:
        z = frames.tokens[:, t_index]
        b = z.shape[0]
        hist = latents[:, : t_index + 1][:, -self.config.history :]
        state_cond = self.state_condition(z, hist)
        cond, cond_mask = state_cond, torch.ones(state_cond.shape[:2], dtype=torch.bool, device=z.device)
        if instr is not None:
            cond = torch.cat([state_cond, instr + self.instruction_type], dim=1)
            cond_mask = torch.cat([cond_mask, imask], dim=1)
        leaves = frames.leaves if frames.leaves is not None else self.heads.leaf_context(b, instr, imask)
        extras = {k: v[:, t_index] for k, v in frames.extras.items()}
        return Encoding(z, cond, cond_mask, leaves, instr, imask, hist, hist_act, extras)

    def encode(self, inputs: ModelInputs, lambda_seg: float | None = None) -> Encoding:
        """Current state Z_t from the T history frames: images (B, T, V, 3, H, W)."""
        b, t = inputs.images.shape[:2]
        bb = self.backbone.encode(inputs.images)
        instr, imask = self.encode_instruction(inputs.instruction_ids, inputs.instruction_mask)
        frames = self.frame_states(
            bb, self.normalize_state(inputs.state), instr, imask, inputs.proposals, inputs.proposal_mask, lambda_seg,
            inputs.leaf_mask,
        )
        hist_act = self.embed_past_actions(inputs.past_actions, b, t, bb.latent)
        return self._encoding(frames, bb.latent, hist_act, instr, imask, t - 1)

    # ---- prediction, semantics, selection ------------------------------------------------------
    def rollout(self, enc: Encoding, actions: torch.Tensor):
        """NORMALISED actions (B, K, H, A) -> states (B, K, J+1, S, D) (index 0 = Z_t) and gates (B, K, J, S, D) or None."""
        b, k = actions.shape[:2]
        e = enc.expand(k)
        pred, gates = self.predict_states(e, e.z, rearrange(actions, "b k h a -> (b k) h a"))
        states = torch.cat([e.z[:, None], pred], dim=1)
        states = rearrange(states, "(b k) m s d -> b k m s d", b=b)
        if gates is not None:
            gates = rearrange(gates, "(b k) j s d -> b k j s d", b=b)
        return states, gates

    def semantics(self, enc: Encoding, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """states (B, K, M, S, D) -> head logits, each (B, K, M, ...) (phase_valid: (B, K, M-1))."""
        b, k = states.shape[:2]
        leaves = repeat(enc.leaves, "b l d -> (b k) l d", k=k)
        out = self.heads(rearrange(states, "b k m s d -> (b k) m s d"), leaves)
        return {name: rearrange(v, "(b k) ... -> b k ...", b=b) for name, v in out.items()}

    def score(self, enc: Encoding, actions: torch.Tensor, leaf_mask: torch.Tensor | None = None):
        """Raw actions (B, K, H, A), leaf_mask (B, L) bool (real goal leaves; padded leaves are
        ignored by the selector, u_k and j_k) -> (Selection, heads, states)."""
        states, _ = self.rollout(enc, self.normalize_actions(actions))
        heads = self.semantics(enc, states)
        return self.selector.select(heads, leaf_mask), heads, states

    def generate(self, enc: Encoding, num_candidates: int = 4, steps: int | None = None, seeds=None, prefix=None, prefix_mask=None,
                 noise_scale: float = 1.0):
        """K raw chunks (B, K, H, A) from independent per-candidate noise, one batched FM call.

        prefix (B, H, A) or (B, K, H, A) raw, prefix_mask (B, H) / (B, K, H): pinned steps are
        returned exactly as given (not through a normalise/un-normalise round trip)."""
        norm_prefix = None if prefix is None else self.normalize_actions(prefix)
        out = self.unnormalize_actions(
            self.fm_head.sample(enc.cond, enc.cond_mask, num_candidates, steps, seeds, norm_prefix, prefix_mask, noise_scale)
        )
        if prefix is not None and prefix_mask is not None:
            k = out.shape[1]
            anchor = prefix if prefix.dim() == 4 else repeat(prefix, "b h a -> b k h a", k=k)
            pm = prefix_mask if prefix_mask.dim() == 3 else repeat(prefix_mask, "b h -> b k h", k=k)
            out = torch.where(pm.bool()[..., None], anchor.to(out.dtype), out)
        return out

    def suffix_mask(self, violation_segment: torch.Tensor) -> torch.Tensor:
        """(B,) first violated segment j* -> prefix mask (B, H): True on the retained segments < j*."""
        steps = torch.arange(self.config.chunk_len, device=violation_segment.device)
        return steps[None] < (violation_segment[:, None] * self.config.segment_len)

    def repair(self, enc: Encoding, chunk: torch.Tensor, violation_segment: torch.Tensor, num_candidates: int = 1, steps=None, seeds=None,
               noise_scale: float = 1.0):
        """Resample the suffix from segment j* of ``chunk`` (B, H, A); the prefix stays exactly pinned."""
        return self.generate(enc, num_candidates, steps, seeds, prefix=chunk, prefix_mask=self.suffix_mask(violation_segment),
                             noise_scale=noise_scale)

    @torch.no_grad()
    def replan(self, inputs: ModelInputs, num_candidates: int = 4, steps: int | None = None, seeds=None, lambda_seg=None, leaf_mask=None) -> dict:
        """One replan's first pass: encode, sample ``num_candidates`` chunks, score them; the decision over them
        (acceptance, resampling, suffix repair within a call budget) is ``srwm.eval.rules.decide``, the one
        decision rule. leaf_mask (B, L) bool defaults to ``inputs.leaf_mask``."""
        leaf_mask = inputs.leaf_mask if leaf_mask is None else leaf_mask
        enc = self.encode(inputs, lambda_seg)
        cands = self.generate(enc, num_candidates, steps, seeds)
        sel, heads, _ = self.score(enc, cands, leaf_mask)
        best = cands[torch.arange(cands.shape[0]), sel.best]
        return {"candidates": cands, "selection": sel, "heads": heads, "chunk": best}

    # ---- training ------------------------------------------------------------------------------
    def forward(self, inputs: ModelInputs, repair_prob: float = 0.5, lambda_seg: float | None = None) -> dict:
        """Training pass over history + future frames (raw actions and state; normalised here).
        Returns every tensor the eleven losses need:

        lewm_pred / lewm_target (B, T+J-1, Db), lewm_latents (B, T+J, Db);
        dyn_pred / dyn_target (B, J, S, D) (target is the encoder's state on the observed future);
        heads: dict (B, J+1, ...) for the expert chunk; negative_heads: dict (B, Nn, J+1, ...)
        (for counterfactual labels of executed negatives); score_pos (B,), score_neg (B, Nn);
        fm_velocity / fm_target (B, H, A) in normalised action units, fm_act_mask / fm_suffix_mask (B, H);
        role variants also: binding (B, R, N), role_patch_attention (B, R, V*P), role_geometry (B, R, 5V) at t.
        """
        cfg = self.config
        if inputs.actions is None or inputs.future_images is None or inputs.future_state is None:
            missing = [n for n in ("actions", "future_images", "future_state") if getattr(inputs, n) is None]
            raise ValueError(f"training forward needs {', '.join(missing)} (a missing future is an error, never a repeat)")
        b, t = inputs.images.shape[:2]
        j = cfg.num_segments
        if inputs.future_state.shape[1] != j or inputs.future_images.shape[1] != j:
            raise ValueError(
                f"future_state / future_images have {inputs.future_state.shape[1]} / {inputs.future_images.shape[1]} "
                f"boundaries, the model config has J={j}"
            )
        images = torch.cat([inputs.images, inputs.future_images.to(inputs.images.dtype)], dim=1)
        state = self.normalize_state(torch.cat([inputs.state, inputs.future_state.to(inputs.state.dtype)], dim=1))
        actions = self.normalize_actions(inputs.actions)
        proposals, pmask = inputs.proposals, inputs.proposal_mask
        if proposals is not None:
            if pmask is None:
                pmask = torch.ones(proposals.shape[:4], dtype=torch.bool, device=proposals.device)
            proposals = torch.cat([proposals, proposals.new_zeros(b, j, *proposals.shape[2:])], dim=1)
            pmask = torch.cat([pmask.bool(), pmask.new_zeros(b, j, *pmask.shape[2:]).bool()], dim=1)

        bb = self.backbone.encode(images)
        instr, imask = self.encode_instruction(inputs.instruction_ids, inputs.instruction_mask)
        # the future frames' states are only the dynamics target, which the loss stops gradients through
        frames = self.frame_states(bb, state, instr, imask, proposals, pmask, lambda_seg, inputs.leaf_mask, grad_frames=t)
        hist_act = self.embed_past_actions(inputs.past_actions, b, t, bb.latent)
        enc = self._encoding(frames, bb.latent, hist_act, instr, imask, t - 1)

        # 1. LeWM objective, teacher-forced over the whole window
        chunk_seg = rearrange(actions, "b (j s) a -> b j s a", j=j)
        act_emb = torch.cat([hist_act, self.backbone.action_embedder(chunk_seg)], dim=1)
        out = {
            "lewm_pred": self.backbone.predictor(bb.latent[:, :-1], act_emb),
            "lewm_target": bb.latent[:, 1:],
            "lewm_latents": bb.latent,
            "dyn_target": frames.tokens[:, t:],  # a stop-gradient target (frame_states' grad_frames)
        }
        # 2. rollouts of the expert chunk and the hard negatives, in one batch
        acts = actions[:, None]
        if inputs.negative_actions is not None:
            acts = torch.cat([acts, self.normalize_actions(inputs.negative_actions.to(acts.dtype))], dim=1)
        states, gates = self.rollout(enc, acts)
        heads = self.semantics(enc, states)
        scores = self.selector(heads, inputs.leaf_mask)
        out["dyn_pred"] = states[:, 0, 1:]
        out["heads"] = {k: v[:, 0] for k, v in heads.items()}
        out["negative_heads"] = {k: v[:, 1:] for k, v in heads.items()}
        out["score_pos"] = scores[:, 0]
        out["score_neg"] = scores[:, 1:]
        if gates is not None:
            out["gates"] = gates[:, 0]
        # 3. flow matching, with suffix inpainting on a random subset of rows
        a1 = actions
        tau = torch.rand(b, device=a1.device, dtype=a1.dtype)
        eps = torch.randn_like(a1)
        repair_rows = torch.rand(b, device=a1.device) < repair_prob
        jstar = torch.randint(1, max(j, 2), (b,), device=a1.device)
        pinned = self.suffix_mask(jstar) & repair_rows[:, None]
        a_tau = tau[:, None, None] * a1 + (1 - tau[:, None, None]) * eps
        a_tau = torch.where(pinned[..., None], a1, a_tau)
        out["fm_velocity"] = self.fm_head(a_tau, tau, enc.cond, enc.cond_mask, pinned)
        out["fm_target"] = a1 - eps
        out["fm_act_mask"] = (~repair_rows[:, None]).expand(-1, cfg.chunk_len).float()
        out["fm_suffix_mask"] = ((~pinned) & repair_rows[:, None]).float()
        for k, v in enc.extras.items():
            out[k] = v
        return out
