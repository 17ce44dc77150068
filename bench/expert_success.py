"""Scripted-expert success on official LIBERO init states, without rendering.

    python bench/expert_success.py --suite libero_goal --inits 10 [--first 0] [--tasks 0,3]

Prints one row per task (successes / episodes, mean and max episode length) and the
suite total; `--json PATH` also writes the raw per-episode records.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", required=True)
    ap.add_argument("--inits", type=int, default=10)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)

    from libero.libero import benchmark

    from srwm.labeling.sources.expert import run_expert
    from srwm.labeling.sources.env import make_env, reset_to, task_bddl
    from srwm.labeling.sources.expert import load_spec

    suite = benchmark.get_benchmark_dict()[args.suite]()
    task_ids = range(suite.n_tasks) if args.tasks is None else [int(t) for t in args.tasks.split(",")]
    records, rows = [], []
    t_all = time.time()
    for tid in task_ids:
        path, task = task_bddl(args.suite, tid)
        spec = load_spec(path)
        init_states = suite.get_task_init_states(tid)
        env = make_env(path)
        succ, lengths = 0, []
        t0 = time.time()
        for k in range(args.first, args.first + args.inits):
            te = time.time()
            try:
                reset_to(env, init_states[k])
                ep = run_expert(env, spec, max_steps=args.max_steps, record_states=False)
                ok, length, log = bool(ep.success), ep.length, ep.log
            except Exception as e:  # one broken episode is a failure with its reason, not the end of the run
                ok, length, log = False, 0, [f"crashed: {type(e).__name__}: {e}", traceback.format_exc(limit=4)]
                try:
                    env.close()
                except Exception:
                    pass
                env = make_env(path)  # the simulator may be left in any state
            succ += ok
            lengths.append(length)
            records.append(dict(suite=args.suite, task=tid, init=k, success=ok, length=length, log=log,
                                seconds=round(time.time() - te, 1)))
            if args.verbose or not ok:
                print(f"  task {tid} init {k}: {'ok  ' if ok else 'FAIL'} len={length} "
                      f"{log[-3:] if not ok else ''}", flush=True)
        env.close()
        n = len(lengths)
        rows.append((tid, succ, n, sum(lengths) / n, max(lengths), task.language))
        print(f"{args.suite} task {tid:2d}: {succ:2d}/{n} ({100 * succ / n:5.1f}%)  len mean {sum(lengths) / n:6.1f} "
              f"max {max(lengths):4d}  [{time.time() - t0:5.1f}s]  {task.language}", flush=True)
    tot = sum(r[1] for r in rows)
    n = sum(r[2] for r in rows)
    lens = [rec["length"] for rec in records]
    print(f"{args.suite} total: {tot}/{n} ({100 * tot / max(n, 1):.1f}%)  mean len {sum(lens) / max(len(lens), 1):.1f}  "
          f"worst task {min(100 * r[1] / r[2] for r in rows):.0f}%  [{time.time() - t_all:.0f}s]", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
