"""Frames labeled per second from stored simulator states, against LIBERO's native check.

Records one short episode (scripted reach-and-grasp, physics only), then times, per frame:
  native:  set state + forward + env._check_success()
  srwm:    set state + forward + full signal read (contact, pads, predicates, fixtures)
           + event labels (grasp window, establish/preserve, conjunction, phase FSM)
Prints frames/s and the per-frame cost ratio srwm / native, measured in the same run.

    python bench/label_throughput.py [--suite libero_10] [--task 2] [--frames 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="libero_10")
    ap.add_argument("--task", type=int, default=2)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.events import label_episode, EpisodeSignals
    from srwm.labeling.fixtures import resolve_fixture_joints
    from srwm.labeling.sim.env import flat_state, load_init_states, make_env, reset_to, set_state, task_ref
    from srwm.labeling.sim.signals import SignalReader

    ref = task_ref(args.suite, args.task)
    spec = resolve_fixture_joints(parse_bddl(ref.bddl_path))
    env = make_env(ref.bddl_path, render=False)
    reset_to(env, load_init_states(ref)[0])
    reader = SignalReader(env, spec)
    e = env.env
    target = e.obj_body_id[next(lf.target for lf in spec.goal_leaves if lf.kind == "relation")]
    states = []
    rng = np.random.default_rng(0)
    for t in range(args.frames):  # reach toward the target, close, lift: frames with and without contact
        d = e.sim.data.body_xpos[target] - reader.read().eef_pos
        grip = 1.0 if t > args.frames // 2 else -1.0
        a = np.r_[np.clip(d / 0.05, -1, 1) if t < args.frames * 0.6 else [0, 0, 0.5], 0, 0, 0, grip]
        env.step(a + np.r_[rng.normal(0, 0.05, 3), 0, 0, 0, 0])
        states.append(flat_state(env))
    states = np.stack(states)
    T = len(states)

    def native():
        for s in states:
            set_state(env, s)
            e._check_success()

    def srwm():
        frames = []
        for s in states:
            set_state(env, s)
            frames.append(reader.read())
        label_episode(spec, EpisodeSignals.stack(frames))

    def best(fn):
        fn()  # warm-up
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts) / T

    t_nat, t_srwm = best(native), best(srwm)
    print(f"task: {args.suite}[{args.task}] {ref.language!r}  leaves={spec.n_leaves}  frames={T}  repeats={args.repeats}")
    print(f"native set_state+forward+_check_success: {t_nat * 1e3:.4f} ms/frame  {1 / t_nat:,.0f} frames/s")
    print(f"srwm full label set:                     {t_srwm * 1e3:.4f} ms/frame  {1 / t_srwm:,.0f} frames/s")
    ok = t_srwm / t_nat <= 3.0 and 1 / t_srwm >= 1000
    print(f"ratio srwm/native per-frame cost: {t_srwm / t_nat:.2f}x  (target <= 3x, >= 1000 frames/s: "
          f"{'met' if ok else 'MISSED'})")
    env.close()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
