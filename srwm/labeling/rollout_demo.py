"""A short labeled rollout of the scripted expert from an official init state, printed per frame."""

from __future__ import annotations

import numpy as np

from srwm.labeling.bddl import parse_bddl
from srwm.labeling.events import PHASES
from srwm.labeling.fixtures import resolve_fixture_joints
from srwm.labeling.sim.env import init_states_for_bddl, make_env, reset_to
from srwm.labeling.sim.recorder import EpisodeRecorder


def run_demo_rollout(bddl_path: str, init_index: int = 0, steps: int = 400, every: int = 1) -> EpisodeRecorder:
    """Run the expert for at most `steps` control steps; print every `every`-th frame's labels."""
    from srwm.labeling.sources.expert import run_expert

    spec = resolve_fixture_joints(parse_bddl(bddl_path))
    states = np.load(init_states_for_bddl(bddl_path))["states"]
    env = make_env(bddl_path, render=False)
    reset_to(env, states[init_index])
    rec = EpisodeRecorder(env, spec)
    rec.record()
    episode = run_expert(env, spec, max_steps=steps, record_states=False, on_step=lambda t, a: rec.record())
    lab = rec.labels()
    print(f"{spec.language!r}: {len(rec.frames)} frames from init state {init_index}, "
          f"expert success={episode.success}")
    print("   t  contact  grasp  " + "  ".join(f"leaf{i}" for i in range(spec.n_leaves)) + "  conj  phase")
    m = lambda v, ok: ("1" if v else "0") if ok else "-"
    for t in range(0, len(rec.frames), every):
        leaves = "  ".join(f"{m(lab.predicate[t, i], lab.predicate_mask[t, i]):>5}" for i in range(spec.n_leaves))
        ph = PHASES[lab.phase[t]] + ("" if lab.phase_mask[t] else "?")
        print(f"{t:4d}  {m(lab.contact[t], lab.contact_mask[t]):>7}  {m(lab.grasp[t], lab.grasp_mask[t]):>5}  "
              f"{leaves}  {m(lab.conjunction[t], lab.conjunction_mask[t]):>4}  {ph}")
    print("('-' = masked/undefined, '?' = phase frame masked at a boundary)")
    env.close()
    return rec
