"""Decision rules on the same candidate streams, and the generation-call accounting (pure logic).

A candidate stream is a noise-seed schedule: at replan r, candidate k of a rollout
always draws its FM noise from ``noise_seed(base, task, init, env_seed, r, k)``, so
every rule of one generator sees the same candidate k for the same observation.
Rules (paper appendix "Candidate Accounting"):

* ``fixed`` k -- always execute candidate k (``candidate0`` is stream 0, the prior);
* ``best_fixed`` -- the fixed stream whose k was chosen on validation (calibration);
* ``random`` -- one of the K candidates uniformly, from a recorded RNG;
* ``selector`` -- argmax of the stage-aware score over the K candidates;
* ``full_resampling`` -- selector; a chunk that fails acceptance (score < eta or a
  predicted violation) is replaced by fresh full chunks, one call each;
* ``suffix_repair`` -- selector; a failing chunk keeps its prefix before the earliest
  predicted violation j* and only the suffix is resampled, one call each.

Resampling and repair share one maximum number of generation calls per replan, every
FM chunk counted (the K first-pass chunks included). A chunk that still fails
acceptance when the budget is spent goes to the registered fallback -- never executed
as if it had passed. Oracle@K (max over the fixed streams per init) is computed from
outcomes, never reported as a selector.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

REPLAN_RULES = ("selector", "full_resampling", "suffix_repair")


def rule_eta(rule: str, eta: float) -> float:
    """The acceptance threshold a rollout under `rule` runs with: the calibrated eta for the rules that score
    and replan (REPLAN_RULES), -inf (every chunk accepted) for the others."""
    return eta if rule in REPLAN_RULES else float("-inf")


def noise_seed(base: int, task: int, init: int, env_seed: int, replan: int, k: int) -> int:
    """Recorded FM noise seed of candidate k at replan r (k >= K: resample / repair calls). 63-bit."""
    key = f"{base}/{task}/{init}/{env_seed}/{replan}/{k}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


def rule_rng(base: int, task: int, init: int, env_seed: int, rule: str) -> np.random.Generator:
    return np.random.default_rng([noise_seed(base, task, init, env_seed, -1, 0), hash_str(rule)])


def hash_str(s: str) -> int:
    return int.from_bytes(hashlib.sha256(s.encode()).digest()[:4], "little")


@dataclass(frozen=True)
class Rule:
    """A concrete rule of one rollout: ``name`` as recorded, ``stream`` the fixed k (or None)."""

    name: str
    stream: int | None = None

    @property
    def kind(self) -> str:
        return "fixed" if self.stream is not None else self.name


def expand_rules(names, K: int, best_fixed_id: int | None) -> tuple[list[Rule], dict[str, Rule]]:
    """Registered rule names -> (rollouts to run, derived rows).

    ``fixed`` expands to streams 1..K-1 (stream 0 is ``candidate0``); ``best_fixed`` is not a
    separate rollout but the row of fixed stream ``best_fixed_id`` (same seeds, same
    outcome), returned in ``derived`` as {"best_fixed": Rule of that stream}.
    """
    run, derived = [], {}
    names = list(names)
    if "candidate0" in names or "fixed" in names or "best_fixed" in names:
        run.append(Rule("candidate0", 0))
    if "fixed" in names:
        run += [Rule("fixed", k) for k in range(1, K)]
    if "best_fixed" in names:
        if best_fixed_id is None:
            raise ValueError("rule best_fixed needs a calibrated best fixed id")
        if not 0 <= best_fixed_id < K:
            raise ValueError(f"best fixed id {best_fixed_id} is outside 0..{K - 1}")
        if best_fixed_id and "fixed" not in names:
            run.append(Rule("fixed", best_fixed_id))
        derived["best_fixed"] = Rule("candidate0", 0) if best_fixed_id == 0 else Rule("fixed", best_fixed_id)
    for n in ("random", *REPLAN_RULES):
        if n in names:
            run.append(Rule(n))
    return run, derived


def first_pass(rule: Rule, K: int, rng: np.random.Generator) -> list[int]:
    """Candidate indices a replan generates first: one stream for fixed / random, all K for the selector."""
    if rule.stream is not None:
        return [rule.stream]
    if rule.name == "random":
        return [int(rng.integers(K))]
    return list(range(K))


@dataclass
class Candidate:
    handle: object  # whatever the caller uses to find the chunk again
    score: float
    violation: int  # earliest predicted violated segment, J = none
    origin: str  # "k<idx>", "resample<i>", "repair<i>"


@dataclass
class Decision:
    chosen: Candidate | None  # None -> fallback
    calls: int  # FM chunks generated at this replan
    accepted: bool  # the executed chunk passed acceptance (always True for rules without acceptance)
    repaired: bool  # resample / repair was attempted
    attempts: list[Candidate] = field(default_factory=list)
    fallback: bool = False

    @property
    def first_violation(self) -> int | None:
        return None if self.chosen is None else self.chosen.violation


def accepts(c: Candidate, eta: float, J: int) -> bool:
    return c.score >= eta and c.violation >= J


def decide(rule: Rule, first: list[Candidate], J: int, eta: float, max_calls: int,
           regenerate: Callable[[str, Candidate, int, int], Candidate] | None = None) -> Decision:
    """One replan's choice from the scored first-pass candidates.

    regenerate(kind, anchor, j_star, i) -> a new scored Candidate: kind "full" (fresh noise,
    the anchor discarded) or "suffix" (anchor's steps before segment j_star pinned); i is
    the attempt number. Only the resample / repair rules call it, at most
    ``max_calls - len(first)`` times.
    """
    calls = len(first)
    if rule.kind in ("fixed", "random"):
        return Decision(first[0], calls, True, False)
    if rule.name not in REPLAN_RULES:
        raise ValueError(f"unknown rule {rule.name!r}")
    best = max(first, key=lambda c: c.score)  # ties: lowest k (max keeps the first)
    if rule.name == "selector":
        return Decision(best, calls, accepts(best, eta, J), False)
    if accepts(best, eta, J):
        return Decision(best, calls, True, False)
    if regenerate is None:
        raise ValueError(f"rule {rule.name} needs a regenerate function")
    attempts, anchor, i = [], best, 0
    while calls < max_calls:
        if rule.name == "full_resampling":
            cand = regenerate("full", anchor, 0, i)
        else:
            jstar = anchor.violation if anchor.violation < J else 0  # low score only: whole chunk
            cand = regenerate("suffix", anchor, jstar, i)
        calls, i = calls + 1, i + 1
        attempts.append(cand)
        if accepts(cand, eta, J):
            return Decision(cand, calls, True, True, attempts)
        if rule.name == "suffix_repair":
            anchor = cand  # repair the repaired chunk from its own earliest violation
    return Decision(None, calls, False, True, attempts, fallback=True)


# ---------------------------------------------------------------------------- outcome metrics

def oracle_at_k(rows, K: int) -> dict[tuple, int]:
    """Oracle@K per (variant, task, init, env seed): max over the fixed streams 0..K-1 of success.

    rows: RolloutRecords (or objects with variant, task_index, init_index, env_seed, rule,
    candidate_id, success). Raises when a stream is missing for a group (an oracle over
    fewer streams would not be Oracle@K).
    """
    streams: dict[tuple, dict[int, int]] = {}
    for r in rows:
        if r.rule == "candidate0":
            k = 0
        elif r.rule == "fixed":
            k = int(r.candidate_id)
        else:
            continue
        if k < K:
            streams.setdefault((r.variant, r.task_index, r.init_index, r.env_seed), {})[k] = int(bool(r.success))
    out = {}
    for key, by_k in streams.items():
        missing = sorted(set(range(K)) - set(by_k))
        if missing:
            raise ValueError(f"Oracle@{K} of {key}: fixed streams {missing} missing")
        out[key] = max(by_k.values())
    return out


def best_fixed_from_validation(success_by_stream: dict[int, list[int]]) -> tuple[int, list[float]]:
    """k with the highest validation success rate (ties: lowest k) and the rates per k."""
    ks = sorted(success_by_stream)
    rates = [float(np.mean(success_by_stream[k])) if success_by_stream[k] else 0.0 for k in ks]
    return ks[int(np.argmax(rates))], rates


def eta_from_validation(best_scores, quantile: float) -> float:
    """Repair threshold: a registered quantile of the selector's best score over validation replans."""
    s = np.asarray(list(best_scores), dtype=np.float64)
    if not len(s):
        raise ValueError("no validation replans to calibrate eta on")
    return float(np.quantile(s, quantile))


__all__ = ["REPLAN_RULES", "rule_eta", "noise_seed", "rule_rng", "Rule", "expand_rules", "first_pass",
           "Candidate", "Decision", "accepts", "decide", "oracle_at_k", "best_fixed_from_validation", "eta_from_validation"]
