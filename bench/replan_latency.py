"""Closed-loop per-replan time of srwm-eval, split into render, model and physics.

One control cycle = decide (encode, K candidates, rollouts, scores, repair within the
budget) + execute the registered prefix, rendering on the way only the frames the next
replan reads. Baseline, measured in the same run on the same env, model and inits: the
same loop with both cameras rendered after every control step, as an env with camera
observations (LIBERO's OffScreenRenderEnv, LeRobot's LIBERO wrapper) does. Warm-up
replans first, then --runs repetitions (mean +- std over runs). Target: on-demand
rendering makes a cycle at least --target times faster than the baseline. Also prints
the projected wall time of a registered run config from the measured cycle.

    .venv/bin/python bench/replan_latency.py [--suite libero_object] [--variants srwm lewm_fm]
        [--checkpoint srwm=RUN_DIR] [--runs 5] [--replans 6] [--warmup 4] [--run-config FILE]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def cycles(te, gen, rule, inits, st, every_step: bool):
    """-> per run: (render, model, physics, total) mean ms per replan."""
    from srwm.eval.rollout import run_rollout

    out = []
    env = te.env
    orig = env.step
    r = te.observer.renderer
    extra = {"s": 0.0}
    if every_step:  # baseline: both cameras after every control step
        def step(a):
            o = orig(a)
            t0 = time.perf_counter()
            te.env.env.sim.forward()
            for c in r.cameras:
                r.render(c)
            extra["s"] += time.perf_counter() - t0
            return o

        env.step = step
    try:
        for i in inits:
            extra["s"] = 0.0
            res = run_rollout(te, gen, rule, te.init_states[i], i, 0, st)
            reps = res.replans
            n = len(reps)
            rend = (sum(x.render_ms for x in reps) + extra["s"] * 1e3) / n
            model = sum(x.model_ms for x in reps) / n
            phys = sum(x.physics_ms for x in reps) / n - (extra["s"] * 1e3 / n if every_step else 0.0)
            out.append((rend, model, phys, rend + model + phys))
    finally:
        env.step = orig
    return np.array(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--variants", nargs="+", default=["srwm", "lewm_fm"])
    p.add_argument("--checkpoint", action="append", default=[], help="VARIANT=PATH (default: random cpu weights)")
    p.add_argument("--K", type=int, default=4)
    p.add_argument("--prefix", type=int, default=8)
    p.add_argument("--render-size", type=int, default=96)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--replans", type=int, default=6, help="replans per run")
    p.add_argument("--warmup", type=int, default=4, help="warm-up replans (the paper uses 100 on a GPU)")
    p.add_argument("--target", type=float, default=1.5)
    p.add_argument("--run-config", default=str(Path(__file__).resolve().parents[1] / "data_manifests" / "runs"
                                              / "libero_object_cpu.toml"))
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from srwm.eval.policy import load_generator, random_generator
    from srwm.eval.rollout import RolloutSettings, TaskEnv
    from srwm.eval.rules import Rule

    ckpts = dict(c.split("=", 1) for c in args.checkpoint)
    te = TaskEnv.make(args.suite, args.task, args.render_size, ["agentview", "robot0_eye_in_hand"])
    rule = Rule("suffix_repair")
    st = RolloutSettings(K=args.K, prefix_steps=args.prefix, step_limit=args.replans * args.prefix,
                         max_calls=args.K + 2, eta=0.0)
    inits = list(range(args.runs))
    print(f"{args.suite} task {args.task}, K={args.K}, prefix {args.prefix} of H=16 control steps, "
          f"render {args.render_size}px x 2 cameras, rule suffix_repair (budget K+2), {args.runs} runs x "
          f"{args.replans} replans after {args.warmup} warm-up replans, torch threads 1")
    print(f"{'variant':<9} {'loop':<18} {'render ms':>12} {'model ms':>12} {'physics ms':>12} {'cycle ms':>12}")
    ok, cycle_ms = True, {}
    for v in args.variants:
        gen = load_generator(ckpts[v]) if v in ckpts else random_generator(v)
        warm = RolloutSettings(**{**st.__dict__, "step_limit": args.warmup * args.prefix})
        cycles(te, gen, rule, [0], warm, False)
        ours = cycles(te, gen, rule, inits, st, False)
        base = cycles(te, gen, rule, inits, st, True)
        for name, a in (("on-demand render", ours), ("render every step", base)):
            m, s = a.mean(0), a.std(0)
            print(f"{v:<9} {name:<18} " + " ".join(f"{m[i]:>6.0f} +- {s[i]:<3.0f}" for i in range(4)))
        share = ours.mean(0)[:3] / ours.mean(0)[3] * 100
        ratio = base[:, 3].mean() / ours[:, 3].mean()
        hit = ratio >= args.target
        ok &= hit
        cycle_ms[v] = ours[:, 3].mean()
        print(f"{v:<9} split render {share[0]:.0f}% / model {share[1]:.0f}% / physics {share[2]:.0f}%; "
              f"speed-up vs render-every-step {ratio:.2f}x (target >= {args.target}x: {'ok' if hit else 'MISSED'})")
    te.close()
    _projection(args.run_config, cycle_ms, args.prefix)
    return 0 if ok else 1


def _projection(path: str, cycle_ms: dict, prefix: int) -> None:
    """Projected wall time of a registered run config at the measured cycle (every rollout to its limit)."""
    from srwm.eval.protocol import load_run_config
    from srwm.eval.rules import expand_rules

    cfg = load_run_config(path)
    rules, _ = expand_rules(cfg.decision.rules, cfg.decision.K, 0)
    per_init = len(rules)
    n = len(cfg.tasks) * len(cfg.test_inits) * len(cfg.seeds) * per_init
    replans = -(-cfg.step_limit // cfg.decision.prefix_steps)
    total_h = 0.0
    for ck in cfg.checkpoints:
        ms = cycle_ms.get(ck.name, max(cycle_ms.values()))
        total_h += n * replans * ms / 3.6e6
    cal_n = len(cfg.validation.tasks or cfg.tasks) * len(cfg.validation.placement_seeds) * (cfg.decision.K + 1)
    cal_h = sum(cal_n * replans * cycle_ms.get(ck.name, max(cycle_ms.values())) / 3.6e6 for ck in cfg.checkpoints)
    print(f"projection {cfg.name}: {n} rollouts per checkpoint x {len(cfg.checkpoints)} checkpoints "
          f"({per_init} rollouts per init), <= {replans} replans each: <= {total_h:.1f} h in one process "
          f"at the measured cycle (+ {cal_h:.1f} h calibration); ~{total_h / 2:.1f} h with --workers 2 on 2 free "
          f"cores; successes end early, so this is an upper bound")


if __name__ == "__main__":
    sys.exit(main())
