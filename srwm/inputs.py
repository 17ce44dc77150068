"""The model's input contract, below both `datasets` (which builds it from stored frames) and `model`
(which reads it): the camera keys, the one image resize, instruction words -> ids, the ``ModelInputs`` batch.

Time layout (see ``model.config``): T history frames ending at the current frame t,
spaced one action segment apart; the chunk A_t = (a_t .. a_{t+H-1}); J future
frames at the segment boundaries t + segment_len * j, j = 1..J.

Instructions: no hub download. The vocabulary is built from the instruction strings of the
tasks being trained on (e.g. every LIBERO task's ``language``) and saved with the checkpoint
as a plain word list (why no bundled sentence encoder: ``model/instruction.py``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np
import torch

CAMERA_KEYS = ("observation.images.image", "observation.images.image2")

PAD, UNK, CLS = "<pad>", "<unk>", "<cls>"
SPECIALS = (PAD, UNK, CLS)
_WORD = re.compile(r"[a-z0-9]+")


def split_words(text: str) -> list[str]:
    """Lower-case alphanumeric words: 'Put the bowl on the plate.' -> ['put', 'the', 'bowl', 'on', 'the', 'plate']."""
    return _WORD.findall(text.lower().replace("_", " "))


@dataclass(frozen=True)
class InstructionVocabulary:
    """Word list; id 0 = pad, 1 = unknown, 2 = CLS (always first token, so no sequence is empty)."""

    words: tuple[str, ...]

    @classmethod
    def from_instructions(cls, instructions) -> "InstructionVocabulary":
        seen = sorted({w for text in instructions for w in split_words(text)})
        return cls(SPECIALS + tuple(seen))

    def __len__(self) -> int:
        return len(self.words)

    def check_fits(self, cfg) -> None:
        """Raise when this vocabulary has more words than the model's embedding table
        (``cfg``: a ``model.config.InstructionConfig``)."""
        if len(self.words) > cfg.vocab_size:
            raise ValueError(
                f"instruction vocabulary has {len(self.words)} words > config.instruction.vocab_size={cfg.vocab_size}"
            )

    def encode(self, texts, max_tokens: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """list[str] -> ids (B, L) int64 and mask (B, L) bool (True = real token)."""
        index = {w: i for i, w in enumerate(self.words)}
        ids = torch.zeros(len(texts), max_tokens, dtype=torch.long)
        for b, text in enumerate(texts):
            toks = [2] + [index.get(w, 1) for w in split_words(text)]
            toks = toks[:max_tokens]
            ids[b, : len(toks)] = torch.tensor(toks)
        return ids.to(device), (ids != 0).to(device)


def prepare_images(frames: np.ndarray, size: int) -> torch.Tensor:
    """Stored or live camera frames (..., H, W, 3) uint8 -> (..., 3, size, size) uint8.

    The one resize both the training windows and the closed-loop evaluator use, so a
    policy sees the same pixels in both: area interpolation when shrinking (no
    aliasing), bilinear when growing; orientation is left as given (frames are
    stored, and must be fed, rotated as LeRobot's LIBERO data, see datasets.schema).
    """
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.shape[-1] != 3:
        raise ValueError(f"prepare_images wants (..., H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}")
    lead, (h, w) = frames.shape[:-3], frames.shape[-3:-1]
    flat = frames.reshape(-1, h, w, 3)
    if (h, w) != (size, size):
        interp = cv2.INTER_AREA if h > size else cv2.INTER_LINEAR
        flat = np.stack([cv2.resize(f, (size, size), interpolation=interp) for f in flat])
    out = torch.from_numpy(np.ascontiguousarray(flat)).permute(0, 3, 1, 2)
    return out.reshape(*lead, 3, size, size)


@dataclass
class ModelInputs:
    images: torch.Tensor  # (B, T, V, 3, H, W) uint8 or float in [0, 1]
    state: torch.Tensor  # (B, T, 8) proprioception
    instruction_ids: torch.Tensor  # (B, L) int64, see InstructionVocabulary
    instruction_mask: torch.Tensor  # (B, L) bool
    actions: torch.Tensor | None = None  # (B, H, 7) expert chunk (training)
    past_actions: torch.Tensor | None = None  # (B, T-1, segment_len, 7) actions between history frames
    future_images: torch.Tensor | None = None  # (B, J, V, 3, H, W) frames at segment boundaries (training)
    future_state: torch.Tensor | None = None  # (B, J, 8)
    negative_actions: torch.Tensor | None = None  # (B, Nn, H, 7) hard negatives (training)
    proposals: torch.Tensor | None = None  # (B, T, V, Pn, Hm, Wm) optional mask proposals in [0, 1]
    proposal_mask: torch.Tensor | None = None  # (B, T, V, Pn) bool, True = proposal present
    leaf_mask: torch.Tensor | None = None  # (B, L_max) bool, True = a real goal leaf of the task (None = all)

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    def to(self, device) -> "ModelInputs":
        return replace(
            self,
            **{f.name: getattr(self, f.name).to(device) for f in fields(self) if getattr(self, f.name) is not None},
        )

    @classmethod
    def from_features(cls, d: dict, camera_keys: tuple[str, ...] = CAMERA_KEYS) -> "ModelInputs":
        """Build from a dict with DESIGN §5 names.

        ``observation.images.*`` (B, T, 3, H, W) are stacked in ``camera_keys`` order;
        ``observation.state`` (B, T, 8); ``instruction_ids`` / ``instruction_mask``;
        optional ``action`` (B, H, 7), ``past_action``, ``future.observation.images.*``,
        ``future.observation.state``, ``negative_action``, ``proposals``, ``proposal_mask``, ``leaf_mask``.
        """
        images = torch.stack([d[k] for k in camera_keys], dim=2)
        future = None
        if all(f"future.{k}" in d for k in camera_keys):
            future = torch.stack([d[f"future.{k}"] for k in camera_keys], dim=2)
        return cls(
            images=images,
            state=d["observation.state"],
            instruction_ids=d["instruction_ids"],
            instruction_mask=d["instruction_mask"].bool(),
            actions=d.get("action"),
            past_actions=d.get("past_action"),
            future_images=future,
            future_state=d.get("future.observation.state"),
            negative_actions=d.get("negative_action"),
            proposals=d.get("proposals"),
            proposal_mask=d.get("proposal_mask"),
            leaf_mask=None if d.get("leaf_mask") is None else d["leaf_mask"].bool(),
        )


def random_inputs(
    config,
    batch_size: int = 2,
    seed: int = 0,
    training: bool = True,
    num_negatives: int = 2,
    num_proposals: int = 3,
    instruction_len: int = 8,
) -> ModelInputs:
    """Random tensors with the feature contract's shapes, for tests, benches and smoke runs."""
    g = torch.Generator().manual_seed(seed)
    b, t, v = batch_size, config.history, config.backbone.num_views
    j, h, a, s = config.num_segments, config.chunk_len, config.action_dim, config.backbone.image_size
    vocab = config.instruction.vocab_size
    ids = torch.randint(3, vocab, (b, instruction_len), generator=g)
    ids[:, 0] = 2
    mask = torch.ones(b, instruction_len, dtype=torch.bool)
    mask[0, instruction_len // 2 :] = False
    ids = ids * mask
    inp = ModelInputs(
        images=torch.randint(0, 256, (b, t, v, 3, s, s), generator=g, dtype=torch.uint8),
        state=torch.randn(b, t, config.state_dim, generator=g),
        instruction_ids=ids,
        instruction_mask=mask,
    )
    inp.leaf_mask = torch.ones(b, config.max_leaves, dtype=torch.bool)
    inp.leaf_mask[:, 2:] = False  # two real goal leaves, the rest padding
    if num_proposals:
        inp.proposals = (torch.rand(b, t, v, num_proposals, 16, 16, generator=g) > 0.7).float()
        inp.proposal_mask = torch.rand(b, t, v, num_proposals, generator=g) > 0.2
    if training:
        inp.actions = torch.randn(b, h, a, generator=g)
        inp.past_actions = torch.randn(b, t - 1, config.segment_len, a, generator=g)
        inp.future_images = torch.randint(0, 256, (b, j, v, 3, s, s), generator=g, dtype=torch.uint8)
        inp.future_state = torch.randn(b, j, config.state_dim, generator=g)
        if num_negatives:
            inp.negative_actions = torch.randn(b, num_negatives, h, a, generator=g)
    return inp
