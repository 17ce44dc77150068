"""The expert's book skill (skills/book.py) on real LIBERO scenes, placements freshly drawn by
LIBERO's own sampler (not test inits), physics only."""

import numpy as np
import pytest


def _expert_on(suite: str, task_id: int, seed: int):
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.env import make_env, task_bddl
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl(suite, task_id)
    spec = load_spec(path)
    env = make_env(path)
    sample_placement(env, seed)
    return env, spec


@pytest.mark.sim
def test_book_is_laid_flat_into_a_shelf_layer_lower_than_it_stands():
    """libero_90 86 ("pick up the book in the middle and place it on the cabinet shelf") under
    sampler seed 900001: the 13.4 cm book does not fit the 13.5 cm layer standing (the top-down
    place and the side entry both fail); it is turned flat in the hand, pushed in through the
    open side with the hand outside the shelf. LIBERO counts it in as soon as its leading end
    is, still held (as in the caddy's compartments), and the episode ends there."""
    from srwm.labeling.sources.expert import run_expert

    env, spec = _expert_on("libero_90", 86, 900001)
    try:
        ep = run_expert(env, spec, record_states=False)
        assert ep.success, ep.log
        assert any(m.startswith("lay black_book_1 flat into wooden_two_layer_shelf_1_top_region") for m in ep.log), ep.log
        assert not any("no side entry" in m or "could not grasp" in m for m in ep.log), ep.log
        inner = env.env
        b = inner.obj_body_id["black_book_1"]
        assert abs(inner.sim.data.body_xmat[b].reshape(3, 3)[2, 2]) < 0.3  # lying: its height axis level
        assert inner._check_success()
        assert np.all(np.abs(ep.actions) <= 1.0 + 1e-9)
        assert np.abs(np.diff(ep.actions[:, :6], axis=0)).max() <= 0.25 + 1e-6
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.parametrize("suite,task_id,expect", [
    ("libero_90", 88, True),  # the yellow book into the shelf's upper layer
    ("libero_90", 89, False),  # ... into its bottom layer: on the table, the hand cannot bring it that low
    ("libero_10", 5, False),  # the book into the caddy's back compartment: open above
    ("libero_90", 42, False),  # the frying pan under the same shelf: no slab
])
def test_lay_in_is_planned_only_for_a_slab_into_a_layer_it_fits_only_lying(suite, task_id, expect):
    from srwm.labeling.sources.expert.core import Expert
    from srwm.labeling.sources.expert.skills import book

    env, spec = _expert_on(suite, task_id, 900002)
    try:
        ex = Expert(env, spec)
        st = [s for s in ex.steps if s.kind == "pick_place"][0]
        plan = book.lay_in_plan(ex, st)
        assert (plan is not None) == expect, (suite, task_id, plan)
        if plan is not None:
            assert plan["ceil"] - plan["floor"] < ex.shape(st.target).height + ex.cfg.book_min_room
            assert np.isclose(np.linalg.norm(plan["u"]), 1.0)
    finally:
        env.close()
