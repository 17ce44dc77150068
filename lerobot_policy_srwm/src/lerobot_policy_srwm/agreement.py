"""``srwm-lerobot-agreement``: ``lerobot-eval``'s per-episode success against ``srwm-eval``'s records, paired.

    srwm-lerobot-agreement outputs/lerobot_eval/a outputs/lerobot_eval/b \\
        --records outputs/eval/libero_object50_test --variant srwm --rule candidate0

Each positional folder is a ``lerobot-eval`` output (its ``eval_info.json``). LeRobot's LIBERO env starts
episode n of a task at official init n (sub-env b of a batch of B at init b, each reset adds B), so episode
n of task t is paired with srwm-eval's rollout of (suite, task t, init n) under the given variant and rule.
srwm-eval may hold several env seeds per init; pairing needs exactly one, so ``--env-seed`` picks it.
Prints each task's successes both ways, the two totals with Wilson intervals, and the paired difference
(lerobot - srwm) with srwm-tables' paired statistics (bootstrap over inits, Newcombe's interval,
McNemar's exact p). Exits 1 when the paired interval excludes 0 (the evaluators disagree), 2 on bad
input; ``--json`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

Key = tuple[str, int, int]  # (suite, task index, init index)


class AgreementError(ValueError):
    """Bad input: names the file and what is wrong."""


def lerobot_successes(folder: Path | str) -> dict[Key, bool]:
    """``{(suite, task, init): success}`` from one ``lerobot-eval`` output folder's ``eval_info.json``."""
    path = Path(folder) / "eval_info.json"
    if not path.is_file():
        raise AgreementError(f"{path}: not found (is {folder} a lerobot-eval --output_dir?)")
    try:
        info = json.loads(path.read_text())
        per_task = info["per_task"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise AgreementError(f"{path}: not a lerobot-eval eval_info.json with per_task metrics ({e!r})") from e
    out: dict[Key, bool] = {}
    for entry in per_task:
        try:
            suite, task, succ = str(entry["task_group"]), int(entry["task_id"]), entry["metrics"]["successes"]
        except (KeyError, TypeError, ValueError) as e:
            raise AgreementError(f"{path}: a per_task entry lacks task_group / task_id / metrics.successes "
                                 f"({e!r})") from e
        for init, s in enumerate(succ):
            key = (suite, task, init)
            if key in out:
                raise AgreementError(f"{path}: {suite} task {task} appears twice")
            out[key] = bool(s)
    return out


def srwm_successes(run_dirs: list[Path | str], variant: str, rule: str, env_seed: int | None = None,
                   K: int | None = None) -> dict[Key, bool]:
    """``{(suite, task, init): success}`` of srwm-eval's rollout records (``srwm.records``) for one variant/rule."""
    from srwm.eval.tables.store import load_store

    df = load_store(run_dirs).rollouts
    if not len(df):
        raise AgreementError(f"{', '.join(map(str, run_dirs))}: no rollout records")
    sel = df[(df.variant == variant) & (df.rule == rule) & (df.mask_condition == "none") & (df.init_kind == "official")]
    if env_seed is not None:
        sel = sel[sel.env_seed == env_seed]
    if K is not None:
        sel = sel[sel.K == K]
    if not len(sel):
        raise AgreementError(f"{', '.join(map(str, run_dirs))}: no official-init rollouts of variant {variant!r} "
                             f"under rule {rule!r} (variants: {sorted(set(df.variant))}, rules: {sorted(set(df.rule))})")
    out: dict[Key, bool] = {}
    for r in sel.itertuples():
        key = (r.suite, int(r.task_index), int(r.init_index))
        if key in out:
            raise AgreementError(f"{r.record_file}: {key} has more than one rollout (several env seeds or K): "
                                 f"pick one with --env-seed / --K")
        out[key] = bool(r.success)
    return out


@dataclass
class Agreement:
    n: int
    lerobot: int  # successes
    srwm: int
    lerobot_ci: tuple[float, float]  # Wilson, percent
    srwm_ci: tuple[float, float]
    diff_pp: float  # lerobot - srwm, percentage points
    boot_ci: tuple[float, float]  # paired bootstrap over inits
    newcombe_ci: tuple[float, float]
    n10: int  # lerobot succeeded, srwm failed
    n01: int
    p_mcnemar: float
    per_task: dict[str, tuple[int, int, int]]  # "suite/task" -> (lerobot, srwm, n)

    @property
    def agree(self) -> bool:
        return self.newcombe_ci[0] <= 0.0 <= self.newcombe_ci[1]


def compare(lerobot: dict[Key, bool], srwm: dict[Key, bool]) -> Agreement:
    """Pair the two on the starts both hold; every lerobot start must have an srwm record."""
    from srwm.eval.tables.stats import paired_comparison, wilson

    missing = sorted(set(lerobot) - set(srwm))
    if missing:
        raise AgreementError(f"{len(missing)} lerobot-eval episode(s) have no srwm-eval record, e.g. {missing[:3]}")
    keys = sorted(lerobot)
    a = {k + (0,): lerobot[k] for k in keys}
    b = {k + (0,): srwm[k] for k in keys}
    p = paired_comparison(a, b)
    per_task: dict[str, list[int]] = {}
    for s, t, _ in keys:
        per_task.setdefault(f"{s}/{t}", [0, 0, 0])
    for k in keys:
        row = per_task[f"{k[0]}/{k[1]}"]
        row[0] += lerobot[k]
        row[1] += srwm[k]
        row[2] += 1
    la, sa = sum(lerobot[k] for k in keys), sum(srwm[k] for k in keys)
    wl, ws = wilson(la, len(keys)), wilson(sa, len(keys))
    return Agreement(len(keys), la, sa, (wl.lo, wl.hi), (ws.lo, ws.hi), p.diff_pp,
                     (p.lo, p.hi), (p.w_lo, p.w_hi), p.n10, p.n01, p.p_mcnemar,
                     {k: tuple(v) for k, v in per_task.items()})


def report(ag: Agreement) -> str:
    lines = ["| task | lerobot-eval | srwm-eval |", "|---|---|---|"]
    lines += [f"| {k} | {a}/{n} | {s}/{n} |" for k, (a, s, n) in ag.per_task.items()]
    total = (f"| all | {ag.lerobot}/{ag.n} [{ag.lerobot_ci[0]:.0f}, {ag.lerobot_ci[1]:.0f}] | "
             f"{ag.srwm}/{ag.n} [{ag.srwm_ci[0]:.0f}, {ag.srwm_ci[1]:.0f}] |")
    diff = (f"lerobot - srwm: {ag.diff_pp:+.1f} pp, paired bootstrap [{ag.boot_ci[0]:+.1f}, {ag.boot_ci[1]:+.1f}], "
            f"Newcombe [{ag.newcombe_ci[0]:+.1f}, {ag.newcombe_ci[1]:+.1f}]; discordant {ag.n10} / {ag.n01} "
            f"(McNemar p = {ag.p_mcnemar:.3g})")
    verdict = "agree: the paired interval holds 0" if ag.agree else "DISAGREE: the paired interval excludes 0"
    lines += [total, "", diff, verdict]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="srwm-lerobot-agreement", description=__doc__.split("\n\n")[0])
    ap.add_argument("lerobot_dirs", nargs="+", help="lerobot-eval --output_dir folders (eval_info.json)")
    ap.add_argument("--records", nargs="+", required=True, help="srwm-eval run directories (rollout records)")
    ap.add_argument("--variant", required=True, help="the checkpoint's model variant in the records (srwm, lewm_fm ...)")
    ap.add_argument("--rule", default="candidate0", help="srwm-eval rule the lerobot-eval run used (default candidate0)")
    ap.add_argument("--env-seed", type=int, default=None, help="srwm-eval env seed to pair with (when there are several)")
    ap.add_argument("--K", type=int, default=None, help="srwm-eval K to pair with (when there are several)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    try:
        lr: dict[Key, bool] = {}
        for d in args.lerobot_dirs:
            part = lerobot_successes(d)
            dup = set(part) & set(lr)
            if dup:
                raise AgreementError(f"{d}: {sorted(dup)[:3]} already read from another folder")
            lr.update(part)
        ag = compare(lr, srwm_successes(args.records, args.variant, args.rule, args.env_seed, args.K))
    except AgreementError as e:
        print(f"srwm-lerobot-agreement: {e}", file=sys.stderr)
        return 2
    print(report(ag))
    if args.json:
        from srwm.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(asdict(ag) | {"agree": ag.agree}, indent=1) + "\n")
    return 0 if ag.agree else 1


if __name__ == "__main__":
    sys.exit(main())
