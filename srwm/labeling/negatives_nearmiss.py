"""near_miss negatives (issue 23): where a policy rollout diverged from success, the policy's own chunk
beside the scripted expert's chunk from the same stored state.

A `policy_rollout` episode (``sources.handover.run_handover``) is the policy's steps up to a hand-over and
the expert's continuation after it. Where the hand-over is a violation the labeler saw (`HANDOVER_TRIGGERS`:
a dropped object, a goal leaf undone, a stall), the source records the step the violation's condition began
(`onset`) and the chunks the policy executed (first step, steps executed, origin). Then

    anchor     the start of the policy's last chunk before the violation: the latest executed model chunk
               start c with c < onset (the chunk that was running when the rollout went wrong, or the one
               before it) and c + H <= the hand-over, c on the dataset's frame grid; every chunk that
               overlaps [c, c + H) came from the model (no safety-layer fallback), so the negative has the
               policy's own kinematics
    negative   the policy's executed actions [c, c + H): they led to the violation
    positive   the first H actions of a freshly built expert (the one that finishes policy rollouts) on the
               stored state at c, its slew limit starting from the executed past action; kept only where
               this expert, left to run within the episode's step limit, finishes the task, so the positive
               is a step on a real success path

Both are executed again from the stored state in the episode's own scene (``negatives.make_task_negatives``):
the negative must replay to the stored state at c + H, the positive to the state the expert reached, each
within `REPLAY_TOL`, else the row is `dropped`. The row belongs to the episode's deviation window (the
policy's part, where the anchor frame's images are). Starting states are the policy_rollout source's own:
sampled training placements only (the manifest refuses official init states for that source).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from srwm.labeling.handover import HANDOVER_TRIGGERS
from srwm.labeling.negatives_expert import drive_expert, restore_anchor
from srwm.labeling.sim.env import unwrap_env
from srwm.labeling.sources.expert import Expert, ExpertConfig

NEAR_MISS = "near_miss"


class NearMissError(ValueError):
    """A policy_rollout record a near_miss cannot be read from (names the file and the episode)."""


@dataclasses.dataclass(frozen=True)
class NearMissRecord:
    """What the negatives need of one policy_rollout episode's hand-over (from its cached meta)."""

    handover: int  # control steps the policy drove
    reason: str  # the hand-over's reason
    onset: int | None  # a violation's: the step its condition began
    chunks: tuple[tuple[int, int, str], ...]  # (first step, steps executed, origin) of each executed chunk
    window: int  # index of the episode's deviation window (the policy's steps) among its windows
    where: str  # the cache file and episode, for messages

    @property
    def violation(self) -> bool:
        return self.reason in HANDOVER_TRIGGERS


def near_miss_record(meta: dict, where: str) -> NearMissRecord | None:
    """An episode cache's meta -> its hand-over record; None for an episode of another source. Raises
    NearMissError naming `where` when a policy_rollout episode lacks what a near_miss is built from
    (a build made before near_miss records the trigger's onset and the policy's chunks)."""
    if (meta.get("episode") or {}).get("source") != "policy_rollout":
        return None
    info = meta.get("source_info") or {}
    h, pol = info.get("handover"), info.get("policy")
    if not isinstance(h, dict) or "step" not in h or "reason" not in h:
        raise NearMissError(f"{where}: policy_rollout episode records no hand-over (source_info.handover)")
    if h["reason"] in HANDOVER_TRIGGERS and h.get("onset") is None:
        raise NearMissError(f"{where}: the {h['reason']!r} hand-over at step {h['step']} records no onset "
                            "(source_info.handover.onset): built before near_miss negatives; rebuild the episode")
    if not isinstance(pol, dict) or not isinstance(pol.get("chunks"), list):
        raise NearMissError(f"{where}: policy_rollout episode records no executed chunks (source_info.policy.chunks): "
                            "built before near_miss negatives; rebuild the episode")
    chunks = []
    for i, c in enumerate(pol["chunks"]):
        try:
            chunks.append((int(c["step"]), int(c["executed"]), str(c["origin"])))
        except (KeyError, TypeError, ValueError) as e:
            raise NearMissError(f"{where}: source_info.policy.chunks[{i}] is not "
                                f"{{step, executed, origin}}: {c!r}") from e
    dev = [i for i, w in enumerate(meta.get("windows") or []) if w.get("pool") == "deviation"]
    if len(dev) != 1:
        raise NearMissError(f"{where}: policy_rollout episode has {len(dev)} deviation windows, expected 1")
    return NearMissRecord(int(h["step"]), str(h["reason"]), None if h.get("onset") is None else int(h["onset"]),
                          tuple(chunks), dev[0], where)


def near_miss_anchor(rec: NearMissRecord, H: int, stride: int) -> tuple[int | None, str]:
    """-> (anchor step, why) -- the anchor of the module docstring, or (None, why none)."""
    if not rec.violation:
        return None, f"hand-over {rec.reason!r} is no violation"
    if rec.onset is None or not 0 < rec.onset <= rec.handover:
        raise NearMissError(f"{rec.where}: onset {rec.onset} of the {rec.reason!r} hand-over is outside "
                            f"(0, {rec.handover}]")
    model = [(s, n) for s, n, o in rec.chunks if not o.startswith("fallback")]
    fallback = [(s, s + n) for s, n, o in rec.chunks if o.startswith("fallback")]
    ok = [s for s, n in model if n > 0 and s % stride == 0 and s < rec.onset and s + H <= rec.handover
          and not any(fs < s + H and s < fe for fs, fe in fallback)]
    if not ok:
        return None, (f"no model chunk starts on the frame grid before the onset (step {rec.onset}) with "
                      f"{H} policy steps before the hand-over (step {rec.handover})")
    return max(ok), "ok"


def near_miss(env, spec, ep: dict, rec: NearMissRecord, H: int, stride: int, config: ExpertConfig | None = None,
              max_steps: int = 600):
    """-> (anchor, negative (H, 7), positive (H, 7), the positive's end state (S,), params) or (None, why).

    ``ep`` as in ``negatives.make_task_negatives`` (states, actions, ctrl, warm; the scene already set).
    Runs the expert from the stored anchor state to the end (at most `max_steps` - anchor steps) and leaves
    the env there: the caller restores before executing."""
    a, why = near_miss_anchor(rec, H, stride)
    if a is None:
        return None, why
    acts = ep["actions"]
    if a + H > len(acts):
        raise NearMissError(f"{rec.where}: anchor {a} + H {H} runs past the episode's {len(acts)} actions")
    restore_anchor(env, ep, a)
    ex = Expert(env, spec, config)  # as ``run_handover`` builds the expert that finishes the rollout
    if a > 0:
        ex.prev = np.clip(np.asarray(acts[a - 1], np.float64), -1, 1)
    out, states, n, failure = drive_expert(env, ex, max(0, max_steps - a), H, as_stored=True)
    if failure is None and not unwrap_env(env)._check_success():
        failure = f"not solved within the episode's {max_steps} steps ({n} expert steps)"
    if failure is not None:
        return None, f"the expert from step {a} does not finish: {failure}"
    if len(out) < H:
        return None, f"the expert from step {a} was done after {len(out)} < H = {H} steps"
    params = dict(handover_step=rec.handover, reason=rec.reason, onset=rec.onset,
                  covers_onset=bool(a < rec.onset <= a + H), expert_steps=int(n))
    return (a, np.asarray(acts[a:a + H], np.float64).copy(), np.stack(out), states[-1], params), "ok"


#: why a kept policy_rollout episode has no near_miss row, as ``near_miss_census`` counts it
NO_NEAR_MISS = ("no violation", "no anchor", "expert did not finish or replay dropped", "no record")


def near_miss_census(records: list[dict], rows: list[dict], H: int, stride: int) -> list[dict]:
    """Per suite task: how many kept policy_rollout episodes got a near_miss row and why the others did not.

    records: a dataset's meta/srwm_episodes.jsonl (one per window; a source episode's windows share its
    ``episode`` and ``source_info``); rows: its negatives.parquet rows. Read from the stored records alone:
    `no violation` (the hand-over was the step limit, the policy's success or stop), `no anchor` (no model
    chunk on the frame grid before the onset with H policy steps before the hand-over), `no record` (built
    before near_miss: no onset or executed chunks stored); a violation with an anchor and no row is `expert
    did not finish or replay dropped` -- the build drops both without a per-episode record (the replay drops
    are counted per type in the build summary), so the two are not told apart here.
    -> [{suite, task_id, language, episodes, near_miss, <each of NO_NEAR_MISS>: n}] (tasks with policy rollouts)."""
    have = {int(r["episode_index"]) for r in rows if r.get("type") == NEAR_MISS}
    src: dict = {}
    for r in records:
        # every window of a source (one too short for the dataset too: its windows are the hand-over's record)
        if (r.get("episode") or {}).get("source") == "policy_rollout" and r.get("window") is not None:
            src.setdefault(r["episode"]["index"], []).append(r)
    out: dict = {}
    for wins in src.values():
        if all(w.get("dataset_episode") is None for w in wins):
            continue  # nothing of it is in the dataset
        wins = sorted(wins, key=lambda w: w.get("window_index", 0))
        r0 = wins[0]
        t = out.setdefault((r0["suite"], r0["task_id"]), dict(suite=r0["suite"], task_id=r0["task_id"],
                                                                language=r0.get("language", ""), episodes=0,
                                                                near_miss=0, **{k: 0 for k in NO_NEAR_MISS}))
        t["episodes"] += 1
        dev = [w.get("dataset_episode") for w in wins if w.get("pool") == "deviation"]
        if any(d in have for d in dev):
            t["near_miss"] += 1
            continue
        meta = dict(episode=r0["episode"], source_info=r0.get("source_info"), windows=[w["window"] for w in wins])
        try:
            rec = near_miss_record(meta, f"episode {r0['episode'].get('index')}")
            why = "no violation" if not rec.violation else \
                "no anchor" if near_miss_anchor(rec, H, stride)[0] is None else NO_NEAR_MISS[2]
        except NearMissError:
            why = "no record"
        t[why] += 1
    return [t for _, t in sorted(out.items())]


__all__ = ["NEAR_MISS", "NO_NEAR_MISS", "NearMissError", "NearMissRecord", "near_miss_record", "near_miss_anchor",
           "near_miss", "near_miss_census"]
