"""Training windows: what `srwm.model` consumes, cut from built LeRobot v3 datasets (contract 2).

    windows = TrainingWindows(roots, WindowConfig.from_model_config(cfg), split="train")
    loader = DataLoader(windows, batch_size=B, sampler=WindowSampler(windows.anchor_table(), B),
                        collate_fn=collate_windows)
    batch = next(iter(loader))            # WindowBatch(inputs: ModelInputs, labels, meta)

Time base (all in 20 Hz control steps; a stored frame is `stride` = 2 steps at 10 fps):
an item anchored at frame t has T history frames one segment (segment_len = H / J
steps = segment_len / stride frames) apart ending at t, the chunk of the H control
actions from t (`action.substeps` of frames t .. t + H/stride - 1, never the first action
of each frame), `past_actions` (T-1, segment_len, 7) between the history frames, and J
future frames at the boundaries t + j * segment_len / stride, j = 1..J, where its labels
are read. A window needs all of those frames in its source rollout -- its own dataset
episode first, then the neighbouring pool windows of the same rollout, which the builder
writes as separate episodes: anchors are only the frames that have them. The one exception is
what the evaluator itself sees at a rollout's start: history frames before the rollout's frame 0
repeat frame 0, with no-op past actions (`eval.observe.History`, LeRobot's policies fill their
observation queues the same way), so windows anchored at frames 0 .. (T-1) * segment_len / stride - 1
exist and equal the evaluator's first inputs.

Labels at boundary j: states (contact, grasp, conjunction, phase, fixture) are the
boundary frame's; events are aggregated over the segment's frames -- establish: any
establishment in the segment; phase_valid: no illegal transition in it; preserve: every
defined frame still holds. Role binding is the ACTIVE leaf's at t: its target / goal boxes
per camera as patch distributions (`boxes_to_patch_distribution`) and normalised centres.

Pools (meta/srwm_episodes.jsonl): `deviation` windows (injected off-demo actions, and a policy_rollout
episode's policy-driven steps) and the steps of a `repair` window before its `suffix_start` are never
positives: their rows carry `mask.action` = 0 (the training loop multiplies the flow-matching masks by it)
and no ranking negative but a reversed one (near_miss, `window_labels.REVERSED_TYPES`: the window's chunk
is the policy's, the negative; the slot holds the scripted expert's chunk from the same state, the
positive); their states, frames and labels still train the world model and heads.

Why one module of this size: it is the window contract (what an item holds and how its indices map
to stored frames); its labels, negatives and metadata already live in window_labels / window_meta.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from srwm.datasets.frame_cache import open_frame_cache
# boundary labels and negatives, metadata / splits / statistics: their own modules, re-exported
# here (every importer reads them from `srwm.datasets.windows`)
from srwm.datasets.window_labels import (  # noqa: F401
    NEG_LEAF, NEG_SCALAR, REVERSED_TYPES, _positive_frames, aggregate_segments, anchor_negatives, boundary_labels,
    boxes_to_patch_distribution, negative_slots, read_negatives,
)
from srwm.datasets.window_meta import (  # noqa: F401
    LEAF_LABELS, SCALAR_LABELS, WindowError, _ranges, aggregate_norm_stats, check_time_base, episode_stats,
    read_columns, read_meta, split_episodes,
)
from srwm.labeling.sim.env import NOOP_ACTION
from srwm.inputs import CAMERA_KEYS, InstructionVocabulary, ModelInputs, split_words
from srwm.timebase import TimeBase, TimedConfig
from srwm.vocab import MAX_LEAVES

log = logging.getLogger(__name__)

LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
POOL_OF_SOURCE = {"expert": "expert", "hdf5": "expert", "deviation": "deviation", "repair": "repair"}


@lru_cache(maxsize=1)
def libero_vocabulary() -> InstructionVocabulary:
    """The instruction vocabulary of every task language of the LIBERO benchmark (train and eval share it)."""
    import contextlib
    import io

    from libero.libero import benchmark

    langs = set()
    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints its task order per suite
        d = benchmark.get_benchmark_dict()
        for name in LIBERO_SUITES:
            suite = d[name]()
            langs |= {suite.get_task(i).language for i in range(suite.n_tasks)}
    return InstructionVocabulary.from_instructions(sorted(langs))


@dataclass
class WindowConfig(TimedConfig):
    """What a window holds; `from_model_config` takes every size from the model's config."""

    history: int = 3  # T
    time_base: TimeBase = field(default_factory=TimeBase)  # H, J control steps (the model's)
    image_size: int = 224
    patch_size: int = 14
    max_tokens: int = 24
    vocab_size: int = 512
    max_leaves: int = MAX_LEAVES
    action_dim: int = 7
    state_dim: int = 8
    num_negatives: int = 4  # Nn slots per item, padded with mask 0
    cache_dir: str | None = None  # frame caches (default: beside each dataset)
    # the train split's first N expert demonstrations of every task (by placement seed); other pools kept:
    # one build serves the learning curve over demonstrations per task (None = all)
    demos_per_task: int | None = None
    progress: bool = True

    @property
    def patch_grid(self) -> int:
        return self.image_size // self.patch_size

    @classmethod
    def from_model_config(cls, cfg, **overrides) -> "WindowConfig":
        kw = dict(history=cfg.history, time_base=cfg.time_base,
                  image_size=cfg.backbone.image_size, patch_size=cfg.backbone.patch_size,
                  max_tokens=cfg.instruction.max_tokens, vocab_size=cfg.instruction.vocab_size,
                  max_leaves=cfg.max_leaves, action_dim=cfg.action_dim, state_dim=cfg.state_dim)
        names = {f.name for f in fields(cls)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise WindowError(f"WindowConfig has no field {bad[0]!r}")
        return cls(**{**kw, **overrides})


@dataclass
class WindowBatch:
    inputs: ModelInputs
    labels: dict  # srwm_objective keys + leaf_mask, mask.action, negatives (see module docstring)
    meta: dict  # lists: pool, dataset, episode_index, frame_index, task, source_episode

    def to(self, device) -> "WindowBatch":
        return WindowBatch(self.inputs.to(device), {k: v.to(device) for k, v in self.labels.items()}, self.meta)


# ------------------------------------------------------------------------------------------------ anchors
def anchors(root: Path, cfg: WindowConfig, part, ep_rows: dict) -> dict[str, np.ndarray]:
    """Every frame of the split's episodes that has a full window, with its rows, pool, stratum and masks.

    The builder writes each pool window of a source rollout (expert prefix, deviation, repair)
    as its own episode, with the same labels and frames where windows overlap. A window's
    history and future frames may lie in a neighbouring window of the same rollout (a
    deviation window is shorter than one window): `span` (N, S) holds the rows of the
    source frames t - (T-1) * sf .. t + J * sf, from the anchor's own episode where it has
    them. An anchor needs every one of them; nothing is padded or repeated.
    """
    T, J, sf, c, stride = cfg.history, cfg.num_segments, part.sf, part.cols, part.stride
    d = np.arange(-(T - 1) * sf, J * sf + 1)  # span offsets (source frames) around the anchor
    n_chunk = cfg.chunk_len // stride
    eps = []
    for e in part.episodes:
        rec = part.records.get(e)
        if rec is None:
            raise WindowError(f"{root}: episode {e} has no record in meta/srwm_episodes.jsonl")
        pool = POOL_OF_SOURCE.get(rec.get("pool"))
        if pool is None:
            raise WindowError(f"{root}: episode {e} has unknown pool {rec.get('pool')!r}")
        a, b = ep_rows[e]
        rollout = (rec.get("episode") or {}).get("index", f"dataset episode {e}")
        fs = int((rec.get("window") or {}).get("frame_start", 0))
        eps.append((e, rec, pool, a, b, rollout, fs))
    valid = np.zeros(len(c["index"]), np.float32)
    timeline: dict = {}  # rollout -> source frame -> a row holding it
    for e, rec, pool, a, b, rollout, fs in eps:
        valid[a:b] = _positive_frames(root, c, rec, pool, a, b, stride)
        tl = timeline.setdefault(rollout, {})
        for k in range(b - a):
            tl.setdefault(fs + k, a + k)
    rollout_ids = {r: i for i, r in enumerate(timeline)}
    used: set = set()  # anchors of reversed pairs that have a window
    cols = {k: [] for k in ("row", "episode", "frame", "pool", "positive", "stratum", "has_negative", "leaf_mask",
                            "span", "rollout", "source_frame", "pre_start")}
    for e, rec, pool, a, b, rollout, fs in eps:
        leaves = [l["predicate"] for l in rec["taskspec"]["goal_leaves"]]
        leaf_mask = (np.arange(cfg.max_leaves) < len(leaves)).astype(np.float32)
        tl = timeline[rollout]
        for f in range(b - a):
            span = [a + f + k if 0 <= f + k < b - a else tl.get(fs + f + k, -1) for k in d]
            # before the rollout's first frame the evaluator has nothing but that frame: its history
            # repeats frame 0 with no-op past actions (eval.observe.History); so does the window
            pre_start = max(0, -(fs + f + int(d[0])))
            if pre_start:
                span[:pre_start] = [tl.get(0, -1)] * pre_start
            if min(span) < 0:
                continue
            span = np.array(span, np.int64)
            t = a + f
            chunk = span[(T - 1) * sf:(T - 1) * sf + n_chunk]
            positive = pool != "deviation" and bool((valid[chunk] > 0.5).all())
            bnd = span[(T - 1) * sf::sf]
            fx, fm = c["label.fixture_state"][bnd], c["mask.fixture_state"][bnd] > 0.5
            event = bool(((fx[1:] != fx[:-1]) & fm[1:] & fm[:-1]).any())
            leaf = int(c["label.active_leaf"][t]) if c["mask.active_leaf"][t] > 0.5 else -1
            pred = leaves[leaf] if 0 <= leaf < len(leaves) else "none"
            phase = int(c["label.phase"][t]) if c["mask.phase"][t] > 0.5 else -1
            negs = anchor_negatives(part.negatives, e, f, positive)
            if not positive and negs:  # a reversed pair: its negative must be this window's own chunk
                _check_reversed(root, e, f, negs, c["action.substeps"][chunk].reshape(cfg.chunk_len, -1))
                used.add((e, f))
            for k, v in (("row", t), ("episode", e), ("frame", f), ("pool", pool), ("positive", positive),
                         ("stratum", f"{rec.get('language', '')}|{pred}|{phase}|{event}"),
                         ("has_negative", any(n["rank"] for n in negs[:cfg.num_negatives])), ("leaf_mask", leaf_mask),
                         ("span", span), ("rollout", rollout_ids[rollout]), ("source_frame", fs + f),
                         ("pre_start", pre_start)):
                cols[k].append(v)
    lost = sorted(k for k, negs in part.negatives.items()
                  if k not in used and any(n.get("type") in REVERSED_TYPES for n in negs))
    if lost:
        log.warning("%s: %d reversed (near_miss) pair(s) at (episode, frame) %s have no window with a full history "
                    "and future there: not trained", root, len(lost), lost[:5])
    out = {k: np.array(v) for k, v in cols.items()}
    out["leaf_mask"] = out["leaf_mask"].reshape(-1, cfg.max_leaves).astype(np.float32)
    out["span"] = out["span"].reshape(-1, len(d)).astype(np.int64)
    for k in ("row", "episode", "frame", "rollout", "source_frame", "pre_start"):
        out[k] = out[k].astype(np.int64)
    out["positive"] = out["positive"].astype(bool)
    out["has_negative"] = out["has_negative"].astype(bool)
    return out


def _check_reversed(root: Path, e: int, f: int, negs: list[dict], chunk: np.ndarray) -> None:
    """A reversed pair reads the window's chunk as its negative: refuse a row whose negative is another chunk."""
    for n in negs:
        err = float(np.abs(np.asarray(n["negative_actions"], np.float32) - chunk).max())
        if err > 1e-5:
            raise WindowError(f"{root}: the {n['type']} row at episode {e} frame {f} has a negative that is not the "
                              f"dataset's chunk there (max abs difference {err:.3g}): its pair cannot be trained")


def first_demos(episodes: list[int], records: dict, n: int) -> list[int]:
    """`episodes` with only the first `n` expert episodes of each task (by placement seed, then index)."""
    expert = sorted((e for e in episodes if records[e].get("pool") == "expert"),
                    key=lambda e: (records[e].get("task_index"), records[e].get("placement_seed") or 0, e))
    seen: dict = {}
    keep = set()
    for e in expert:
        t = records[e].get("task_index")
        if seen.get(t, 0) < n:
            keep.add(e)
            seen[t] = seen.get(t, 0) + 1
    return [e for e in episodes if records[e].get("pool") != "expert" or e in keep]


# ------------------------------------------------------------------------------------------------ dataset
class _Part:
    """One dataset: its arrays, frame cache, episode records, negatives and anchors of one split."""

    def __init__(self, root: Path, cfg: WindowConfig, split: str, vocab: InstructionVocabulary):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root = root
        meta = read_meta(root)
        self.name = meta["srwm"].get("repo_id", root.name)
        check_time_base(root, meta, cfg)
        self.stride = int(meta["srwm"]["stride"])
        self.sf = cfg.segment_len // self.stride  # frames per segment
        self.episodes = split_episodes(root, meta["info"], split)
        ds = LeRobotDataset(self.name, root=root)
        cams = meta["srwm"]["cameras"]  # LeRobot image suffix -> simulator camera
        self.cams = [cams[k.rsplit(".", 1)[1]] for k in CAMERA_KEYS]
        self.cols = read_columns(root, ds, self.cams)
        n = len(self.cols["index"])
        if not np.array_equal(self.cols["index"], np.arange(n)):
            raise WindowError(f"{root}: frame rows are not in `index` order")
        self.frames = open_frame_cache(ds, CAMERA_KEYS, cfg.image_size, cfg.cache_dir, cfg.progress) \
            if self.episodes else None
        self.size = ds.meta.features[CAMERA_KEYS[0]]["shape"][1]  # stored width (= height)
        tasks = ds.meta.tasks
        self.language = {int(r.task_index): str(t) for t, r in tasks.iterrows()}
        self.tokens = {ti: vocab.encode([s], cfg.max_tokens) for ti, s in self.language.items()}
        for s in self.language.values():
            if len(split_words(s)) + 1 > cfg.max_tokens:
                log.warning("%s: instruction %r has %d words + CLS > max_tokens %d: truncated", root, s,
                            len(split_words(s)), cfg.max_tokens)
        self.records = {r["dataset_episode"]: r for r in meta["episodes"]}
        if cfg.demos_per_task is not None and split == "train":
            self.episodes = first_demos(self.episodes, self.records, cfg.demos_per_task)
        ep_rows = {int(e["episode_index"]): (int(e["dataset_from_index"]), int(e["dataset_to_index"]))
                   for e in ds.meta.episodes}
        self.negatives = read_negatives(root, cfg, self.episodes)
        self.anchors = anchors(root, cfg, self, ep_rows)
        self.norm_parts = episode_stats(root, [e for e in self.episodes
                                                  if self.records[e]["pool"] != "deviation"] or self.episodes)

    def __getstate__(self):  # DataLoader workers (spawn) re-map the cache instead of copying it
        d = dict(self.__dict__)
        d["frames"] = None if self.frames is None else str(self.frames.filename)
        return d

    def __setstate__(self, d):
        if isinstance(d.get("frames"), str):
            d["frames"] = np.load(d["frames"], mmap_mode="r")
        self.__dict__.update(d)


class TrainingWindows(torch.utils.data.Dataset):
    """Windows of one split over one or more built datasets (`roots`); items are deterministic.

    `norm_stats` {"action", "observation.state"} -> {"mean", "std", "min", "max"} (lists) are
    the split's own statistics (actions over the 20 Hz substeps, deviation windows excluded).
    """

    def __init__(self, roots, cfg: WindowConfig, split: str = "train", vocabulary: InstructionVocabulary | None = None):
        if split not in ("train", "val"):
            raise WindowError(f"split must be 'train' or 'val', got {split!r}")
        roots = [Path(roots)] if isinstance(roots, (str, Path)) else [Path(r) for r in roots]
        if not roots:
            raise WindowError("TrainingWindows: no dataset roots given")
        self.cfg, self.split = cfg, split
        self.vocabulary = vocabulary or libero_vocabulary()
        if len(self.vocabulary) > cfg.vocab_size:
            raise WindowError(f"instruction vocabulary has {len(self.vocabulary)} words > the model config's "
                              f"vocab_size {cfg.vocab_size}")
        self.parts = [_Part(r, cfg, split, self.vocabulary) for r in roots]
        empty = [str(p.root) for p in self.parts if not p.episodes]
        if len(empty) == len(self.parts):
            raise WindowError(f"no dataset has {split!r} episodes: {', '.join(empty)}")
        for r in empty:
            log.warning("%s: no %r episodes in meta/info.json splits; it adds no windows", r, split)
        self.index = np.concatenate([np.stack([np.full(len(p.anchors["row"]), k), np.arange(len(p.anchors["row"]))], 1)
                                     for k, p in enumerate(self.parts)])
        if not len(self.index):
            need = (cfg.history - 1 + cfg.num_segments) * self.parts[0].sf + 1
            raise WindowError(f"no {split!r} window in {', '.join(map(str, roots))}: an episode needs at least "
                              f"{need} frames (T={cfg.history} history, J={cfg.num_segments} segments)")
        self.norm_stats = aggregate_norm_stats([p.norm_parts for p in self.parts if p.episodes])

    def __len__(self) -> int:
        return len(self.index)

    def anchor_table(self) -> dict:
        """Per window: pool, stratum id (task, predicate, phase, fixture event), segment keys (N, J), has_negative."""
        keys, strata, seg, pools, neg = {}, [], [], [], []
        seg_ids: dict = {}
        h0 = (self.cfg.history - 1)
        for p in self.parts:
            a, c = p.anchors, p.cols
            for s in a["stratum"]:
                strata.append(keys.setdefault(s, len(keys)))
            # a segment's identity is its content: the task, the state it starts from and its
            # control actions (state to 1 mm / mrad, actions to 1e-3). Overlapping pool windows
            # of one rollout, repeated demonstrations and static stretches share it.
            for span in a["span"]:
                row = []
                for j in range(self.cfg.num_segments):
                    rows = span[(h0 + j) * p.sf:(h0 + j + 1) * p.sf]
                    key = (p.language[int(c["task_index"][rows[0]])],
                           np.round(c["observation.state"][rows[0]], 3).tobytes(),
                           np.round(c["action.substeps"][rows], 3).tobytes())
                    row.append(seg_ids.setdefault(key, len(seg_ids)))
                seg.append(row)
            pools += list(a["pool"])
            neg.append(a["has_negative"])
        return dict(pool=np.array(pools), stratum=np.array(strata), segments=np.array(seg, np.int64).reshape(-1, self.cfg.num_segments),
                    has_negative=np.concatenate(neg), strata=list(keys))

    def __getitem__(self, i: int) -> dict:
        k, j = self.index[i]
        p = self.parts[k]
        a = {key: v[j] for key, v in p.anchors.items()}
        cfg, sf = self.cfg, p.sf
        t, span = int(a["row"]), a["span"]  # span: rows of source frames t - (T-1)*sf .. t + J*sf
        h0 = (cfg.history - 1) * sf  # the anchor's place in the span
        hist, fut = span[:h0 + 1:sf], span[h0 + sf::sf]
        c, sub = p.cols, p.cols["action.substeps"]
        n_chunk = cfg.chunk_len // p.stride
        ids, mask = p.tokens[int(c["task_index"][t])]
        inputs = {
            "images": torch.from_numpy(np.ascontiguousarray(p.frames[hist])),
            "state": torch.from_numpy(c["observation.state"][hist]),
            "instruction_ids": ids[0],
            "instruction_mask": mask[0],
            "actions": torch.from_numpy(sub[span[h0:h0 + n_chunk]].reshape(cfg.chunk_len, -1)),
            "past_actions": torch.from_numpy(_past_actions(sub, span[:h0], int(a["pre_start"]))
                                             .reshape(cfg.history - 1, cfg.segment_len, -1)),
            "future_images": torch.from_numpy(np.ascontiguousarray(p.frames[fut])),
            "future_state": torch.from_numpy(c["observation.state"][fut]),
            "leaf_mask": torch.from_numpy(p.anchors["leaf_mask"][j] > 0.5),
        }
        labels = boundary_labels(c, fut, span[h0 + 1:].reshape(cfg.num_segments, sf))
        labels.update(self._binding(p, t))
        labels["leaf_mask"] = torch.from_numpy(p.anchors["leaf_mask"][j])
        labels["mask.action"] = torch.full((cfg.chunk_len,), float(a["positive"]))
        neg_actions, neg_labels = negative_slots(p.negatives, int(a["episode"]), int(a["frame"]),
                                                    bool(a["positive"]), c, t, cfg)
        inputs["negative_actions"] = neg_actions
        labels.update(neg_labels)
        rec = p.records[int(a["episode"])]
        meta = dict(pool=str(a["pool"]), dataset=p.name, episode_index=int(a["episode"]), frame_index=int(a["frame"]),
                    task=p.language[int(c["task_index"][t])],
                    source_episode=rec.get("source_episode") or f"episode{rec['episode']['index']}")
        return {"inputs": inputs, "labels": labels, "meta": meta}

    def _binding(self, p: _Part, t: int) -> dict:
        """The active leaf's target / goal at frame t: patch distribution (V*P), centres (V, 2) in [0, 1]."""
        c, out = p.cols, {}
        leaf = int(c["label.active_leaf"][t])
        active = bool(c["mask.active_leaf"][t]) and 0 <= leaf < self.cfg.max_leaves
        leaf = max(leaf, 0)
        for role in ("target", "goal"):
            boxes = np.stack([c[f"label.{role}_box.{cam}"][t, leaf] for cam in p.cams]) / p.size
            centre = np.stack([c[f"label.{role}_center.{cam}"][t, leaf] for cam in p.cams]) / p.size
            valid = np.array([bool(c[f"mask.{role}_box.{cam}"][t, leaf]) and bool(c[f"mask.{role}_center.{cam}"][t, leaf])
                              for cam in p.cams]) & active
            # boxes become patch distributions in collate_windows, one batched call
            out[f"_box.{role}"] = torch.from_numpy(np.clip(boxes, 0, 1).astype(np.float32))
            out[f"mask.{role}_patch"] = torch.tensor(float(valid.all()))
            out[f"{role}_center"] = torch.from_numpy(np.clip(centre, 0, 1).astype(np.float32))
            out[f"mask.{role}_center"] = torch.from_numpy(valid.astype(np.float32))
        out["_grid"] = torch.tensor(self.cfg.patch_grid)
        return out


def _past_actions(substeps: np.ndarray, rows: np.ndarray, pre_start: int) -> np.ndarray:
    """(F, stride, 7) executed actions of the history frames `rows`; the first `pre_start` lie before
    the rollout's frame 0, where the evaluator's wait executed no-ops (`NOOP_ACTION`)."""
    out = substeps[rows].copy()
    out[:pre_start] = NOOP_ACTION
    return out


def collate_windows(items: list[dict]) -> WindowBatch:
    """Items of `TrainingWindows` -> WindowBatch: tensors stacked on a new batch axis, meta as lists."""
    inputs = {k: torch.stack([it["inputs"][k] for it in items]) for k in items[0]["inputs"]}
    labels = {k: torch.stack([it["labels"][k] for it in items]) for k in items[0]["labels"]}
    grid = int(labels.pop("_grid")[0])
    for role in ("target", "goal"):
        labels[f"{role}_patch"] = boxes_to_patch_distribution(labels.pop(f"_box.{role}"),
                                                              labels[f"mask.{role}_center"] > 0.5, grid)
    meta = {k: [it["meta"][k] for it in items] for k in items[0]["meta"]}
    return WindowBatch(ModelInputs(**inputs), labels, meta)


__all__ = ["WindowConfig", "WindowBatch", "WindowError", "TrainingWindows", "collate_windows", "libero_vocabulary",
           "LIBERO_SUITES"]
