"""Phases of real scripted-expert rollouts in multi-leaf tasks (issue 14 item 3).

The expert acts in a physics-only LIBERO env from a placement LIBERO's own sampler draws
under a recorded seed (official init states are for closed-loop testing only); its per-step
states are recorded once per task and relabeled through the simulator (`label_states`).
The checks are physical, read from the simulator's own signals and states: a held object's
leaf stays active until it is let go of, release comes with the finger gap widening, no
"dropped" reading unless the object falls, and the drawer opening an `In drawer` leaf needs
is that leaf's interaction.
"""

import numpy as np
import pytest

from srwm.labeling import events as ev
from srwm.labeling.bddl import parse_bddl
from srwm.labeling.fixtures import resolve_fixture_joints
from srwm.labeling.sim.env import make_env, reset_to, task_ref
from srwm.labeling.sim.recorder import label_states

pytestmark = pytest.mark.sim

SEEDS = (0, 1, 2)  # LIBERO's placement sampler seeds, tried in order until the expert succeeds
MIXED_LIBERO_10 = (2, 3, 8, 9)  # goals with an object leaf and a fixture leaf (checked by parsing below)


def _goal_kinds(suite: str, task: int) -> set[str]:
    return {lf.kind for lf in parse_bddl(task_ref(suite, task).bddl_path).goal_leaves}


@pytest.fixture(scope="module")
def rollout():
    """(suite, task) -> (spec, Episode, EpisodeSignals, EpisodeLabels), each rolled out once."""
    from srwm.labeling.sources.expert import run_expert

    cache = {}

    def get(suite: str, task: int):
        if (suite, task) not in cache:
            ref = task_ref(suite, task)
            spec = resolve_fixture_joints(parse_bddl(ref.bddl_path))
            env = make_env(ref.bddl_path, render=False)
            try:
                logs = []
                for seed in SEEDS:  # the labels are under test here, not the expert (test_expert_sim)
                    reset_to(env, None, reset=True, seed=seed)
                    ep = run_expert(env, spec, max_steps=1500)
                    logs.append(f"seed {seed}: {ep.log}")
                    if ep.success:
                        break
                assert ep.success, f"{suite} task {task}: the expert failed from every seed: {logs}"
                sig, lab = label_states(env, spec, ep.states)
                qpos = {}
                for r, lf in enumerate(spec.goal_leaves):  # the joint of each `In <drawer>` goal, from the states
                    region = spec.regions.get(lf.goal)
                    if lf.predicate == "in" and region is not None and region.kind == "fixture_site":
                        joint = _region_joint(spec, region)
                        if joint is not None:
                            adr = env.env.sim.model.get_joint_qpos_addr(joint)
                            qpos[r] = ep.states[:, 1 + adr]
            finally:
                env.close()
            cache[suite, task] = (spec, ep, sig, lab, qpos)
        return cache[suite, task]

    return get


def _region_joint(spec, region) -> str | None:
    """The articulated joint that moves a fixture region (LIBERO's own site -> joint rule)."""
    from libero.libero.envs.objects import get_object_fn

    from srwm.labeling.fixtures import _site_joints

    obj = get_object_fn(spec.fixtures[region.target])(name=region.target)
    joints = _site_joints(obj, region.key)
    return joints[0] if joints else None


def _first(mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else -1


def test_the_mixed_libero_10_tasks_are_found_by_parsing():
    mixed = tuple(i for i in range(10) if {"relation", "fixture"} <= _goal_kinds("libero_10", i))
    assert mixed == MIXED_LIBERO_10


@pytest.mark.parametrize("task", MIXED_LIBERO_10)
def test_object_leaf_reads_grasp_transport_align_release_then_fixture_phases(rollout, task):
    spec, ep, sig, lab, qpos = rollout("libero_10", task)
    ph, act = lab.phase, lab.active_leaf
    T = len(ph)
    assert lab.phase_valid[lab.phase_valid_mask].all(), "an expert demo reads an illegal phase transition"
    gap = sig.gripper_qpos[:, 0] - sig.gripper_qpos[:, 1]
    cfg = ev.EventConfig()
    relations = [lf.index for lf in spec.goal_leaves if lf.kind == "relation" and not lab.predicate[0, lf.index]]
    fixtures = [lf.index for lf in spec.goal_leaves if lf.kind == "fixture"]
    assert relations
    for r in relations:
        mine = act == r
        firsts = [_first(mine & (ph == p)) for p in (ev.GRASP, ev.TRANSPORT, ev.ALIGN, ev.RELEASE)]
        assert min(firsts) >= 0 and firsts == sorted(firsts), (task, r, firsts)
        # held (stable two-pad grasp on its target): that leaf is active and never in approach
        held = lab.grasp_leaf[:, r] & lab.grasp_leaf_mask[:, r]
        assert (act[held] == r).all() and not (ph[held] == ev.APPROACH).any(), (task, r)
        # release comes with the gripper opening: the gap widens within the lookahead
        rel = _first(mine & (ph == ev.RELEASE))
        assert (np.diff(gap[rel - 1: rel + cfg.open_lookahead + 1]) > cfg.open_eps).any(), (task, r, rel)
        assert gap[mine & (ph == ev.RELEASE)].min() >= gap[rel - 1] - 1e-3
        # the leaf is established by the release, or for an `In <drawer>` leaf by the close of that
        # drawer after it: LIBERO's drawer region is fixed to the cabinet, so an object let go in a
        # drawer pulled out past the region is in only once the drawer is pushed shut (libero_10
        # task 3 from seed 0 lets the bowl go 12 cm out of the region)
        by = rel + cfg.release_window
        shut = [f for f in fixtures if spec.goal_leaves[f].predicate == "close"
                and spec.goal_leaves[f].target == spec.goal_leaves[r].goal]
        if r in qpos and shut:
            work = np.flatnonzero((act == shut[0]) & np.isin(ph, (ev.INTERACT, ev.TRANSITION)))
            assert work.size, (task, r, "the drawer is never shut")
            by = max(by, int(work[-1]) + cfg.release_window)
        assert lab.predicate[min(T - 1, by), r], (task, r, rel, by)
        # a fixture leaf worked on after this object (close the drawer / the door) starts after its release
        for f in fixtures:
            work = np.flatnonzero((act == f) & np.isin(ph, (ev.INTERACT, ev.TRANSITION)))
            if spec.goal_leaves[f].predicate == "close":
                assert work.size and work[0] > rel, (task, f, rel)
    # "dropped" (transport -> approach) only where the target really falls away from the gripper
    for t in np.flatnonzero((ph[:-1] == ev.TRANSPORT) & (ph[1:] == ev.APPROACH)) + 1:
        r = act[t]
        z = sig.target_pos[t:t + cfg.fall_window, r, 2]
        assert (z < sig.target_pos[t - 1, r, 2] - cfg.fall_height).any(), (task, t)
    assert ph[-1] == ev.COMPLETE


def test_implicit_drawer_opening_is_interaction_of_the_in_leaf(rollout):
    """libero_goal task 3 ("open the top drawer and put the bowl inside"): one `In` leaf, the
    drawer opening is implied. Frames where the drawer joint moves (read from the stored
    states) are that leaf's transition, the grip on the handle around them its interaction."""
    spec, ep, sig, lab, qpos = rollout("libero_goal", 3)
    (leaf,) = spec.goal_leaves
    assert leaf.predicate == "in" and 0 in qpos
    q = qpos[0]
    moving = np.zeros(len(q), bool)
    moving[1:] = np.abs(np.diff(q)) > 1e-3
    moving &= ~sig.contact[:, 0]  # the drawer itself moving, not the bowl pushing it
    assert moving.sum() >= 10, "the expert never opened the drawer"
    ph = lab.phase
    assert (lab.active_leaf == 0).all()
    assert not (ph[moving] == ev.APPROACH).any()
    assert (ph[moving] == ev.TRANSITION).mean() >= 0.9
    s, e = np.flatnonzero(moving)[[0, -1]]
    assert ev.INTERACT in ph[max(0, s - 20):s] and ev.INTERACT in ph[e + 1:e + 20]
    assert lab.phase_valid[lab.phase_valid_mask].all()
    # then the bowl: grasped, carried and aligned into the drawer (the expert's episode ends
    # once LIBERO reports success, the bowl possibly still held: no release claimed here)
    after = np.arange(len(ph)) > e
    firsts = [_first(after & (ph == p)) for p in (ev.GRASP, ev.TRANSPORT, ev.ALIGN)]
    assert min(firsts) >= 0 and firsts == sorted(firsts), firsts
    assert lab.predicate[-1, 0]
