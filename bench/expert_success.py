"""Scripted-expert success without rendering, on official init states or freshly sampled placements.

    python bench/expert_success.py --suite libero_goal --inits 0-9 [--tasks 0,3] [--min-suite 0.99 --min-task 0.94]
    python bench/expert_success.py --suite libero_goal --inits 40,42 --tasks 5
    python bench/expert_success.py --suite libero_object --sampled 10 [--seed 100000]

`--inits` takes ranges and lists of official init indices ("0-9", "40-49", "0,3,40-42");
`--sampled N` instead draws N placements per task from LIBERO's own sampler under the seeds
`seed + k` (recorded in the JSON). Prints one row per task (successes / episodes, mean and
max episode length), every failure with its reason, and the suite total; exits 1 when the
suite rate is under --min-suite or a task under --min-task (the missed target is printed).
`--json PATH` writes the per-episode records; `--set key=value` changes an ExpertConfig field (a list field: `key=45,60`).
`--env build` runs in the dataset build's env (`make_build_env`: offscreen renderer, soft resets) instead of
the physics-only hard-reset one: a placement that only a soft reset gets wrong shows there (LIBERO places an
object on a fixture's region relative to the fixture's pose before the reset).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback

os.environ.setdefault("MUJOCO_GL", "egl")


def parse_inits(text: str) -> list[int]:
    """'0-9,40,42-44' -> [0..9, 40, 42, 43, 44]; a bad item is an error naming it."""
    out = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-"))
                if b < a:
                    raise ValueError
                out += list(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise SystemExit(f"--inits: bad item {part!r} (want N or A-B)") from None
    return out


def code_version() -> str | None:
    """The commit the bench runs (with "+dirty" for uncommitted changes), or None outside git:
    the env's reset is not in the expert config's hash, so a record names its code too."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        rev = subprocess.run(["git", "-C", here, "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return rev + ("+dirty" if dirty else "")


def parse_set(items: list[str]) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"--set: bad item {it!r} (want key=value)")
        k, v = it.split("=", 1)
        num = (lambda x: float(x) if "." in x or "e" in x else int(x))
        out[k] = v == "true" if v in ("true", "false") else [num(x) for x in v.split(",")] if "," in v else num(v)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", required=True)
    ap.add_argument("--inits", default="0-9", help="official init indices: '0-9', '40,42', '0-4,40-44'")
    ap.add_argument("--sampled", type=int, default=0, help="N freshly sampled placements per task instead")
    ap.add_argument("--seed", type=int, default=100_000, help="first sampler seed (--sampled)")
    ap.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--min-suite", type=float, default=None, help="target suite success rate, e.g. 0.99")
    ap.add_argument("--min-task", type=float, default=None, help="target per-task success rate, e.g. 0.94")
    ap.add_argument("--set", nargs="*", default=[], help="ExpertConfig overrides key=value")
    ap.add_argument("--json", default=None)
    ap.add_argument("--env", choices=("physics", "build"), default="physics",
                    help="physics: hard-reset env, no renderer; build: the dataset build's env (soft resets)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)

    from libero.libero import benchmark

    from srwm.labeling.sources.env import make_env, reset_to, task_bddl
    from srwm.labeling.sources.expert import ExpertConfig, LeafFailed, load_spec, run_expert

    cfg = ExpertConfig.from_dict(parse_set(args.set))
    suite = benchmark.get_benchmark_dict()[args.suite]()
    task_ids = range(suite.n_tasks) if args.tasks is None else [int(t) for t in args.tasks.split(",")]
    if args.sampled:
        starts = [("seed", args.seed + k) for k in range(args.sampled)]
        what = f"{args.sampled} sampled placements per task (seeds {args.seed}..{args.seed + args.sampled - 1})"
    else:
        starts = [("init", k) for k in parse_inits(args.inits)]
        what = f"official inits {args.inits}"
    if args.env == "build":
        from srwm.labeling.sim.render import make_build_env

        make_env = lambda p: make_build_env(p, 96, ("agentview", "robot0_eye_in_hand"))  # noqa: E731
    print(f"{args.suite}: {what}; {args.env} env; expert config {cfg.hash()[:12]}", flush=True)
    records, rows = [], []
    t_all = time.time()
    for tid in task_ids:
        path, task = task_bddl(args.suite, tid)
        spec = load_spec(path)
        init_states = suite.get_task_init_states(tid)
        env = make_env(path)
        succ, lengths = 0, []
        t0 = time.time()
        for kind, k in starts:
            te = time.time()
            try:
                if kind == "init":
                    reset_to(env, init_states[k])
                else:
                    from srwm.labeling.sim.env import sample_placement

                    sample_placement(env, k)
                ep = run_expert(env, spec, config=cfg, max_steps=args.max_steps, record_states=False)
                ok, length, log = bool(ep.success), ep.length, ep.log
                reason = None if ok else (log[-1] if log else "no success")
            except LeafFailed as e:  # the expert's own failure: its reason
                ep = getattr(e, "episode", None)
                ok, length, reason = False, ep.length if ep is not None else 0, str(e)
                log = ep.log if ep is not None else [reason]
            except Exception as e:  # one broken episode is a failure with its reason, not the end of the run
                ok, length, reason = False, 0, f"crashed: {type(e).__name__}: {e}"
                log = [reason, traceback.format_exc(limit=4)]
                try:
                    env.close()
                except Exception:
                    pass
                env = make_env(path)  # the simulator may be left in any state
            succ += ok
            lengths.append(length)
            records.append(dict(suite=args.suite, task=tid, **{kind: k}, success=ok, length=length, reason=reason,
                                log=log, seconds=round(time.time() - te, 1)))
            if args.verbose or not ok:
                print(f"  task {tid} {kind} {k}: {'ok  ' if ok else 'FAIL'} len={length}"
                      + ("" if ok else f"  {reason}"), flush=True)
        env.close()
        n = len(lengths)
        rows.append((tid, succ, n))
        print(f"{args.suite} task {tid:2d}: {succ:2d}/{n} ({100 * succ / n:5.1f}%)  len mean {sum(lengths) / n:6.1f} "
              f"max {max(lengths):4d}  [{time.time() - t0:5.1f}s]  {task.language}", flush=True)
    tot = sum(r[1] for r in rows)
    n = sum(r[2] for r in rows)
    lens = [rec["length"] for rec in records]
    rate = tot / max(n, 1)
    worst = min(rows, key=lambda r: r[1] / r[2])
    print(f"{args.suite} total: {tot}/{n} ({100 * rate:.1f}%)  mean len {sum(lens) / max(len(lens), 1):.1f}  "
          f"worst task {worst[0]} {worst[1]}/{worst[2]}  [{time.time() - t_all:.0f}s]", flush=True)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(dict(suite=args.suite, starts=what, env=args.env, expert_config=cfg.to_dict(), config_hash=cfg.hash(),
                           code=code_version(), episodes=records), f, indent=1)
        os.replace(tmp, args.json)
    missed = []
    if args.min_suite is not None and rate < args.min_suite:
        missed.append(f"suite {100 * rate:.1f}% < {100 * args.min_suite:.1f}%")
    if args.min_task is not None:
        missed += [f"task {r[0]} {r[1]}/{r[2]} < {100 * args.min_task:.0f}%" for r in rows if r[1] / r[2] < args.min_task]
    if missed:
        print("MISSED TARGET: " + "; ".join(missed), flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
