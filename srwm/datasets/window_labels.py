"""Labels of a training window read at its J boundaries, its negatives, and which frames are positives.

`boundary_labels`: states at each boundary frame, events aggregated over the segment's frames
(`aggregate_segments`); `read_negatives` / `negative_slots`: the ranking negatives of an
anchor (negatives.parquet) as Nn padded slots with their counterfactual outcome labels;
`_positive_frames`: the frames whose actions may be a positive. `cfg` is the window's
`srwm.datasets.windows.WindowConfig` (this module sits below it and does not import it).

A reversed type (`REVERSED_TYPES`: near_miss) is anchored where the dataset's own chunk is the NEGATIVE: in
a policy_rollout episode's deviation window the chunk at the anchor is the policy's executed one, and the
row's positive is the scripted expert's chunk from the same stored state (`positive_actions`). Its slot
holds that positive with the positive's executed outcomes (`pos_*`), and the pair is read the other way
round: the window's chunk is the negative, the slot the positive (`srwm.train.metrics.ranking_pairs`). Such
a row is used only at an anchor that is no positive (its window's chunk is never imitated, `mask.action`
0), and only where the window's chunk is the row's negative (`actions`); every other type only at positive
anchors, as before.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from srwm.datasets.schema import NEGATIVE_TYPES
from srwm.datasets.window_meta import WindowError

#: counterfactual outcome keys of every negative slot, (J,) or (J, L) each
NEG_SCALAR = ("contact", "grasp", "conjunction", "phase", "phase_valid")
NEG_LEAF = ("predicate", "establish", "preserve", "fixture_state", "fixture_joint")
#: negative types whose slot holds the row's positive and whose negative is the window's own chunk (module docstring)
REVERSED_TYPES = ("near_miss",)
assert set(REVERSED_TYPES) <= set(NEGATIVE_TYPES)


def boxes_to_patch_distribution(boxes: torch.Tensor, valid: torch.Tensor, grid: int) -> torch.Tensor:
    """Image-space boxes per view -> a footprint distribution over all views' patches.

    boxes: (B, V, 4) normalised (x0, y0, x1, y1); valid: (B, V) bool -> (B, V*P), rows sum
    to 1 over valid views (all zero when no view is valid). A box smaller than a patch
    falls back to the patch containing its centre.
    """
    c = (torch.arange(grid, device=boxes.device, dtype=boxes.dtype) + 0.5) / grid
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    xx, yy = xx.flatten(), yy.flatten()
    x0, y0, x1, y1 = (boxes[..., i : i + 1] for i in range(4))
    inside = (xx >= x0) & (xx <= x1) & (yy >= y0) & (yy <= y1)  # (B, V, P)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    ix = (cx * grid).long().clamp(0, grid - 1)
    iy = (cy * grid).long().clamp(0, grid - 1)
    centre = torch.zeros_like(inside).scatter_(-1, iy * grid + ix, True)
    inside = torch.where(inside.any(-1, keepdim=True), inside, centre) & valid[..., None].bool()
    w = inside.float()
    w = w.flatten(-2)  # (B, V*P)
    return w / w.sum(-1, keepdim=True).clamp_min(1.0)


def aggregate_segments(v: np.ndarray, m: np.ndarray, rule: str) -> tuple[np.ndarray, np.ndarray]:
    """Frame labels (J, sf, ...) of each segment's frames -> segment labels (J, ...) and masks (rules: `srwm.datasets.windows`).

    any: establish -- an event on any frame; all: phase_valid -- no illegal transition on any
    frame; hold: preserve -- every defined frame still holds. Undefined frames never decide a 0/1
    the defined ones do not already decide.
    """
    v, m = v > 0.5, m > 0.5
    if rule == "any":
        seen = (v & m).any(1)
        return seen.astype(np.float32), (seen | m.all(1)).astype(np.float32)
    bad = (~v & m).any(1)
    if rule == "all":
        return (~bad).astype(np.float32), (bad | m.all(1)).astype(np.float32)
    return (~bad & m.any(1)).astype(np.float32), m.any(1).astype(np.float32)


def boundary_labels(c: dict, fut: np.ndarray, seg: np.ndarray) -> dict[str, torch.Tensor]:
    """Labels at the J boundary rows `fut` (J,), events over each segment's rows `seg` (J, sf):
    (J,) scalar keys, (J, L) per-leaf keys, each with its mask."""
    out = {}
    for k in ("contact", "grasp", "conjunction", "phase", "fixture_state", "fixture_joint"):
        v = c[f"label.{k}"][fut]
        out[k] = torch.from_numpy(v.astype(np.int64) if k == "phase" else v.astype(np.float32))
        out[f"mask.{k}"] = torch.from_numpy(c[f"mask.{k}"][fut].astype(np.float32))
    for k, rule in (("establish", "any"), ("phase_valid", "all"), ("preserve", "hold")):
        lab, mask = aggregate_segments(c[f"label.{k}"][seg], c[f"mask.{k}"][seg], rule)
        out[k], out[f"mask.{k}"] = torch.from_numpy(lab), torch.from_numpy(mask)
    return out


def read_negatives(root: Path, cfg, episodes: list[int]) -> dict:
    """(episode, anchor frame) -> [negative]: actions (H, 7), rank (outcome differs), executed, outcomes.

    A reversed type's (`REVERSED_TYPES`) actions and outcomes are its row's positive (`positive_actions`,
    `pos_*`); its `negative_actions` (H, 7) are the row's negative, which the anchor's window chunk must be."""
    path = root / "negatives.parquet"
    if not path.exists():
        raise WindowError(f"{root}: no negatives.parquet")
    import pyarrow.parquet as pq

    rows = pq.read_table(path).to_pylist()
    want, out = set(episodes), {}
    J, L, H = cfg.num_segments, cfg.max_leaves, cfg.chunk_len
    bounds = cfg.time_base.boundaries()
    for r in rows:
        if r["episode_index"] not in want or r.get("dropped"):
            continue
        if list(r["boundaries"]) != bounds:
            raise WindowError(f"{path}: negative boundaries {r['boundaries']} != the model's {bounds}")
        executed = bool(r.get("executed"))
        rev = r["type"] in REVERSED_TYPES
        if rev and r.get("positive_actions") is None:
            raise WindowError(f"{path}: {r['type']} row at episode {r['episode_index']} frame {r['anchor_frame']} "
                              "has no positive_actions")
        slot, tag = ("positive_actions", "pos") if rev else ("actions", "neg")  # what the slot holds
        neg = dict(type=r["type"], actions=np.asarray(r[slot], np.float32).reshape(H, -1), executed=executed,
                   rank=executed and r.get("same_outcome") is False, outcome={})
        if rev:
            neg["negative_actions"] = np.asarray(r["actions"], np.float32).reshape(H, -1)
        for k in NEG_SCALAR + NEG_LEAF:
            if executed and r.get(f"{tag}_{k}") is not None and r.get(f"{tag}_{k}_mask") is not None:
                shape = (J, L) if k in NEG_LEAF else (J,)
                neg["outcome"][k] = (np.asarray(r[f"{tag}_{k}"]).reshape(shape),
                                     np.asarray(r[f"{tag}_{k}_mask"]).reshape(shape))
        out.setdefault((r["episode_index"], r["anchor_frame"]), []).append(neg)
    return out


def anchor_negatives(negs: dict, episode: int, frame: int, positive: bool) -> list[dict]:
    """The negatives used at an anchor: every type but the reversed ones where the anchor's chunk is a positive,
    only the reversed ones (whose negative is that chunk) where it is not."""
    return [n for n in negs.get((episode, frame), []) if (n.get("type") in REVERSED_TYPES) != positive]


def negative_slots(negs: dict, episode: int, frame: int, positive: bool, c: dict, t: int, cfg):
    """Nn slots at the anchor -> negative_actions (Nn, H, 7) and the negative labels (see contract 2).

    establish / preserve of a negative are read from its predicate truth at the boundaries
    (with the anchor frame's as boundary 0): established = false -> true between two
    boundaries; preserved = still true where true at the previous boundary. A reversed type's slot
    holds its row's positive and that positive's outcomes (module docstring).
    """
    n, J, L = cfg.num_negatives, cfg.num_segments, cfg.max_leaves
    acts = np.zeros((n, cfg.chunk_len, cfg.action_dim), np.float32)
    # negative_type: index into schema.NEGATIVE_TYPES (-1: an empty slot or a type this schema does not name)
    lab = {"mask.negative": np.zeros(n, np.float32), "negative_executed": np.zeros(n, np.float32),
           "negative_type": np.full(n, -1, np.int64)}
    for k in NEG_SCALAR + NEG_LEAF:
        shape = (n, J, L) if k in NEG_LEAF else (n, J)
        lab[f"negative.{k}"] = np.zeros(shape, np.int64 if k == "phase" else np.float32)
        lab[f"mask.negative.{k}"] = np.zeros(shape, np.float32)
    rows = anchor_negatives(negs, episode, frame, positive)
    for s, neg in enumerate(rows[:n]):
        acts[s] = neg["actions"]
        lab["mask.negative"][s] = float(neg["rank"])
        lab["negative_executed"][s] = float(neg["executed"])
        lab["negative_type"][s] = NEGATIVE_TYPES.index(neg["type"]) if neg.get("type") in NEGATIVE_TYPES else -1
        o = dict(neg["outcome"])
        for k, (v, m) in o.items():
            lab[f"negative.{k}"][s] = v
            lab[f"mask.negative.{k}"][s] = m
        if "predicate" in o and "establish" not in o:
            p, m = o["predicate"][0] > 0.5, o["predicate"][1] > 0.5
            p0 = np.concatenate([(c["label.predicate"][t] > 0.5)[None], p[:-1]])
            m0 = np.concatenate([(c["mask.predicate"][t] > 0.5)[None], m[:-1]])
            lab["negative.establish"][s], lab["mask.negative.establish"][s] = ~p0 & p, m0 & m
            lab["negative.preserve"][s], lab["mask.negative.preserve"][s] = p, p0 & m0 & m
    out = {k: torch.from_numpy(v) for k, v in lab.items()}
    return torch.from_numpy(acts), out


def _positive_frames(root: Path, c: dict, rec: dict, pool: str, a: int, b: int, stride: int) -> np.ndarray:
    """(b - a,) 1 where a frame's actions may be a positive: the builder's per-frame `mask.action`,
    else its positive_frame_start (a repair window's suffix_start); never in a deviation window."""
    if pool == "deviation":
        return np.zeros(b - a, np.float32)
    if "mask.action" in c:
        return c["mask.action"][a:b].astype(np.float32)
    first = rec.get("positive_frame_start")
    if first is None and pool == "repair":
        w = rec.get("window") or {}
        if w.get("suffix_start") is None:
            raise WindowError(f"{root}: repair episode {rec.get('dataset_episode')} records no window.suffix_start")
        first = -(-(int(w["suffix_start"]) - int(w["frame_start"]) * stride) // stride)
    out = np.zeros(b - a, np.float32)
    out[int(first or 0):] = 1
    return out
