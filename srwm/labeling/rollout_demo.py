"""A short labeled rollout from an official init state, printed frame by frame.

The motion is a plain reach-close-lift toward the first relation leaf's target (or the
first fixture leaf's body), read from privileged state; it exists to show the labels
change with the physics, not to solve the task (that is the scripted expert's job).
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.bddl import parse_bddl
from srwm.labeling.events import PHASES
from srwm.labeling.fixtures import resolve_fixture_joints
from srwm.labeling.sim.env import init_states_for_bddl, make_env, reset_to
from srwm.labeling.sim.recorder import EpisodeRecorder


def reach_grasp_lift(env, rec: EpisodeRecorder, steps: int) -> None:
    e = env.env
    leaf = next((lf for lf in rec.spec.goal_leaves if lf.kind == "relation"), rec.spec.goal_leaves[0])
    body = e.obj_body_id[leaf.fixture.body if leaf.fixture else leaf.target]
    goal = e.sim.data.body_xpos[body].copy()
    stage, hold = "above", 0
    for _ in range(steps):
        eef = rec.reader.read().eef_pos
        if stage == "above":
            d, grip = goal + [0, 0, 0.10] - eef, -1.0
            stage = "down" if np.linalg.norm(d) < 0.01 else stage
        elif stage == "down":
            d, grip = goal - eef, -1.0
            stage = "close" if np.linalg.norm(d) < 0.008 else stage
        elif stage == "close":
            d, grip, hold = np.zeros(3), 1.0, hold + 1
            stage = "lift" if hold >= 10 else stage
        else:
            d, grip = goal + [0, 0, 0.15] - eef, 1.0
        env.step(np.r_[np.clip(d / 0.05 * 1.5, -1, 1), 0, 0, 0, grip])
        rec.record()


def run_demo_rollout(bddl_path: str, init_index: int = 0, steps: int = 60) -> EpisodeRecorder:
    spec = resolve_fixture_joints(parse_bddl(bddl_path))
    states = np.load(init_states_for_bddl(bddl_path))["states"]
    env = make_env(bddl_path, render=False)
    reset_to(env, states[init_index])
    rec = EpisodeRecorder(env, spec)
    rec.record()
    reach_grasp_lift(env, rec, steps)
    lab = rec.labels()
    print(f"{spec.language!r}: {len(rec.frames)} frames from init state {init_index}")
    print("   t  contact  grasp  " + "  ".join(f"leaf{i}" for i in range(spec.n_leaves)) + "  conj  phase")
    m = lambda v, ok: ("1" if v else "0") if ok else "-"
    for t in range(len(rec.frames)):
        leaves = "  ".join(f"{m(lab.predicate[t, i], lab.predicate_mask[t, i]):>5}" for i in range(spec.n_leaves))
        ph = PHASES[lab.phase[t]] + ("" if lab.phase_mask[t] else "?")
        print(f"{t:4d}  {m(lab.contact[t], lab.contact_mask[t]):>7}  {m(lab.grasp[t], lab.grasp_mask[t]):>5}  "
              f"{leaves}  {m(lab.conjunction[t], lab.conjunction_mask[t]):>4}  {ph}")
    print("('-' = masked/undefined, '?' = phase frame masked at a boundary)")
    env.close()
    return rec
