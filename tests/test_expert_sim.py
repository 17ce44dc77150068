"""The scripted expert solves one task of each LIBERO goal form (real simulator, no cameras)."""

import contextlib

import numpy as np
import pytest

from srwm.labeling.sources.expert import solve_task as expert_episode


@contextlib.contextmanager
def sampled_scene(suite: str, task_id: int, seed: int):
    """(env, spec) on the placement LIBERO's own sampler draws for the task under `seed` (a
    training-distribution scene, never a test init); the env is closed on exit."""
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.env import make_env, task_bddl
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl(suite, task_id)
    env = make_env(path)
    try:
        sample_placement(env, seed)
        yield env, load_spec(path)
    finally:
        env.close()

# (suite, task id, official init, goal form, a line the expert must have logged or None,
# whether the goal survives letting go: the caddy compartment's box starts 3 mm above its floor,
# so LIBERO counts the book as in only while held, which is where its own demos end too).
GOAL_FORMS = [
    ("libero_spatial", 0, 0, "on object (bowl on plate)", None, True),
    ("libero_object", 1, 0, "in basket", None, True),
    ("libero_goal", 1, 0, "on stove cook region", None, True),
    ("libero_goal", 2, 0, "on cabinet top", None, True),
    ("libero_goal", 9, 0, "on inclined rack shelf (laid down)", None, True),
    ("libero_goal", 0, 0, "open drawer", None, True),
    # init 2: the opened drawer would hang over the bowl, which is moved out of its way first
    ("libero_goal", 3, 2, "open drawer then in drawer", "out from under", True),
    ("libero_goal", 7, 0, "turn on stove", None, True),
    ("libero_goal", 6, 0, "on object (cream cheese in bowl)", None, True),
    ("libero_goal", 5, 0, "push plate to a table zone", None, True),
    ("libero_10", 3, 0, "in drawer then close drawer", None, True),
    # init 3: the book must be turned to fit the compartment before the spot in it is chosen
    ("libero_10", 5, 3, "in desk caddy", None, False),
    # the heating region is closed above: in sideways through the open door, then shut it
    ("libero_10", 9, 0, "in microwave (side entry) then close it", "side entry", True),
    # a microwave that starts shut: pulled open by its handle, then pushed open from inside
    ("libero_90", 35, 0, "open a closed hinged door", None, True),
    # a stove that starts on: the knob's whole face stalls, its lever alone turns it off
    ("libero_90", 39, 0, "turn off stove", "pushing its lever", True),
]


@pytest.mark.sim
@pytest.mark.parametrize("suite,task_id,init,form,logged,released", GOAL_FORMS, ids=[f[3] for f in GOAL_FORMS])
def test_expert_goal_form(suite, task_id, init, form, logged, released):
    from srwm.datasets.sources import release_tail

    env, spec, _, ep = expert_episode(suite, task_id, init)
    try:
        assert ep.success, f"{suite}/{task_id} ({form}) failed: {ep.log}"
        assert env.env._check_success()
        if logged is not None:
            assert any(logged in m for m in ep.log), ep.log
        # what the dataset builder does next (open, lift) leaves the goal achieved
        release_tail(env, 20)
        assert env.env._check_success() == released, f"{suite}/{task_id} ({form}) after letting go"
        # bounded, smooth actions
        assert np.all(np.abs(ep.actions) <= 1.0 + 1e-9)
        assert np.abs(np.diff(ep.actions[:, :6], axis=0)).max() <= 0.25 + 1e-6
        assert ep.states.shape[0] == ep.length + 1
    finally:
        env.close()


def test_plan_order_opens_before_in_and_closes_last():
    from srwm.labeling.sources.env import task_bddl
    from srwm.labeling.sources.expert import load_spec, plan_order

    steps = plan_order(load_spec(task_bddl("libero_goal", 3)[0]))
    assert [s.kind for s in steps] == ["open", "pick_place"] and steps[0].implicit
    # the microwave's heating region: an implicit open (bound to the door by the Expert)
    steps = plan_order(load_spec(task_bddl("libero_10", 9)[0]))
    assert [s.kind for s in steps] == ["open", "pick_place", "close"] and steps[0].implicit
    steps = plan_order(load_spec(task_bddl("libero_10", 8)[0]))
    assert steps[0].kind == "turnon" and [s.kind for s in steps[1:]] == ["pick_place", "pick_place"]


@pytest.mark.sim
@pytest.mark.parametrize("suite,task_id,closed", [
    ("libero_10", 9, True),  # the microwave's heating region, under its own roof
    ("libero_goal", 3, False),  # a drawer: the cabinet above is not the drawer's own body
    ("libero_object", 0, False),  # the basket, open on top
])
def test_side_entry_only_into_regions_closed_above(suite, task_id, closed):
    from srwm.labeling.sources.env import make_env, reset_to, task_bddl, task_init_states
    from srwm.labeling.sources.expert import Expert, load_spec

    path, _ = task_bddl(suite, task_id)
    env = make_env(path)
    try:
        reset_to(env, task_init_states(suite, task_id)[0])
        ex = Expert(env, load_spec(path))
        goals = [lf.goal for lf in ex.spec.goal_leaves if lf.predicate == "in"]
        assert goals
        assert all((ex.closed_above(g) is not None) == closed for g in goals)
    finally:
        env.close()


@pytest.mark.sim
def test_recheck_redoes_a_leaf_a_later_skill_undid(tmp_path):
    """A real libero_goal scene with the goal (Close middle drawer) (In bowl middle drawer), run
    in BDDL order: the close holds at once (or is done first), the in-leaf's implicit open undoes
    it, and only the re-check after the place shuts the drawer again."""
    from srwm.labeling.sources.env import make_env, reset_to, task_bddl, task_init_states
    from srwm.labeling.sources.expert import ExpertConfig, load_spec, plan_order, run_expert

    src, _ = task_bddl("libero_goal", 3)
    text = open(src).read()
    region = "wooden_cabinet_1_middle_region"
    goal = f"(:goal\n    (And (Close {region}) (In akita_black_bowl_1 {region}))\n  )\n\n)\n"
    path = tmp_path / "close_then_in_middle_drawer.bddl"
    path.write_text(text[:text.index("(:goal")] + goal)
    spec = load_spec(str(path))
    cfg = ExpertConfig(order_leaves=False)
    assert [s.kind for s in plan_order(spec, ordered=False)] == ["close", "open", "pick_place"]
    env = make_env(str(path))
    try:
        reset_to(env, task_init_states("libero_goal", 3)[0])
        ep = run_expert(env, spec, config=cfg, record_states=False)
        assert ep.success, ep.log
        assert any(m.startswith(f"redo close({region}") for m in ep.log), ep.log
        assert all(env.env._eval_predicate([lf.predicate, *lf.args]) for lf in spec.goal_leaves)
    finally:
        env.close()


@pytest.mark.sim
def test_failures_raise_one_error_with_the_reason_and_the_partial_episode():
    import dataclasses

    from srwm.labeling.sources.env import make_env, reset_to, task_bddl, task_init_states
    from srwm.labeling.sources.expert import ExpertConfig, LeafFailed, load_spec, run_expert

    path, _ = task_bddl("libero_goal", 7)
    spec = load_spec(path)
    env = make_env(path)
    try:
        reset_to(env, task_init_states("libero_goal", 7)[0])
        # a skill that gets no attempt: the step fails, the reason names it
        with pytest.raises(LeafFailed, match=r"turnon\(flat_stove_1 -> on\) not achieved after 0 attempts") as err:
            run_expert(env, spec, config=ExpertConfig(max_attempts=0), record_states=True)
        ep = err.value.episode
        assert not ep.success and ep.states.shape[0] == ep.length + 1 and ep.actions.shape == (ep.length, 7)
        # a leaf kind the expert has no skill for
        bad = dataclasses.replace(spec, goal_leaves=(dataclasses.replace(spec.goal_leaves[0], predicate="up",
                                                                          kind="unary"),))
        with pytest.raises(LeafFailed, match="unsupported leaf up"):
            run_expert(env, bad)
    finally:
        env.close()


@pytest.mark.sim
def test_push_sets_aside_an_object_that_bars_every_route():
    """libero_goal 5 on a placement LIBERO's own sampler draws under seed 500000 (a training-
    distribution scene, not a test init): the cream cheese stands so near the stove's front
    zone that the plate fits there only once the cheese is set down elsewhere."""
    from srwm.labeling.sources.expert import Expert, run_expert
    from srwm.labeling.sources.expert.skills.push import push_route

    with sampled_scene("libero_goal", 5, 500000) as (env, spec):
        ex = Expert(env, spec)
        goal = "main_table_stove_front_region"
        assert push_route(ex, "plate_1", goal) is None
        assert push_route(ex, "plate_1", goal, ignore=("cream_cheese_1",)) is not None
        ep = run_expert(env, spec, record_states=False)
        assert ep.success, ep.log
        assert "move cream_cheese_1 out of the way of pushing plate_1" in ep.log, ep.log
        assert env.env._check_success()


@pytest.mark.sim
def test_bowl_on_the_stove_in_a_soft_reset_env_starts_on_the_stove_and_is_solved():
    """libero_spatial 7 on placements LIBERO's sampler draws under fresh seeds, in a soft-reset
    env as the dataset build uses: LIBERO puts the bowl at the stove's pose + the cook region's
    world position, right only while the stove sits where a fresh model has it. Unless the reset
    puts the stove back, the second placement in one env lands the bowl off the table (every
    build episode of the task failed so)."""
    from libero.libero.envs.env_wrapper import ControlEnv

    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.env import task_bddl
    from srwm.labeling.sources.expert import load_spec, run_expert

    path, _ = task_bddl("libero_spatial", 7)
    spec = load_spec(path)
    env = ControlEnv(bddl_file_name=path, horizon=2000, ignore_done=True, hard_reset=False, has_renderer=False,
                     has_offscreen_renderer=False, use_camera_obs=False)
    try:
        for seed in (600002, 600003):
            sample_placement(env, seed)
            assert env.env._eval_predicate(["on", "akita_black_bowl_1", "flat_stove_1_cook_region"]), \
                f"seed {seed}: the bowl does not start on the stove"
        ep = run_expert(env, spec, record_states=False)
        assert ep.success, ep.log
        assert env.env._check_success()
    finally:
        env.close()


@pytest.mark.sim
def test_drawer_pull_the_arm_cannot_finish_is_finished_from_inside():
    """libero_90 23 ("close the bottom drawer of the cabinet and open the top drawer") on a
    placement LIBERO's sampler draws under seed 700000 (not a test init): the bottom drawer is
    shut first (the open top one would hang over its front); the level pull of the top drawer
    stops 6 mm short of LIBERO's open range, the arm's wrist against the wine rack beside the
    cabinet, and the drawer is dragged the rest of the way from inside, top down."""
    from srwm.labeling.sources.expert import run_expert

    with sampled_scene("libero_90", 23, 700000) as (env, spec):
        ep = run_expert(env, spec, record_states=False)
        assert ep.success, ep.log
        starts = [m for m in ep.log if m.startswith("start ")]
        assert starts[0].startswith("start close(white_cabinet_1_bottom_region"), ep.log
        assert "drag white_cabinet_1_top_region open from inside" in ep.log, ep.log
        assert env.env._check_success()


@pytest.mark.sim
def test_drawer_with_a_handle_too_low_to_pinch_is_hooked_open():
    """libero_90 6 ("open the bottom drawer of the cabinet") on a placement LIBERO's sampler
    draws under seed 900000 (not a test init): the bottom drawer's handle is 4.6 cm over the
    table, where the level pinch's hand would meet the table; the closed fingers, pitched
    down, hook behind the bar and pull it open. The middle drawer of libero_goal's cabinet
    (11.9 cm up) is not hooked: that suite's pinch is unchanged."""
    import numpy as np

    from srwm.labeling.sources import geometry as geo
    from srwm.labeling.sources.expert import run_expert
    from srwm.labeling.sources.expert.core import Expert
    from srwm.labeling.sources.expert.skills import drawer

    def pull_dir(ex, jname):
        u = geo.joint_axis_world(ex.sim, jname)[1] * -1.0  # these drawers open toward -axis
        u[2] = 0
        return u / np.linalg.norm(u)

    with sampled_scene("libero_goal", 0, 900000) as (env, spec):
        ex = Expert(env, spec)
        assert not drawer.handle_low(ex, "wooden_cabinet_1_middle_level", pull_dir(ex, "wooden_cabinet_1_middle_level"))

    with sampled_scene("libero_90", 6, 900000) as (env, spec):
        ex = Expert(env, spec)
        assert drawer.handle_low(ex, "wooden_cabinet_1_bottom_level", pull_dir(ex, "wooden_cabinet_1_bottom_level"))
        ep = run_expert(env, spec, record_states=False)
        assert ep.success, ep.log
        assert "hook wooden_cabinet_1_bottom_region open by its low handle" in ep.log, ep.log
        assert env.env._check_success()


@pytest.mark.sim
def test_shallow_bowl_is_pinched_over_its_floor_and_a_35mm_bowl_is_not_pushed():
    """libero_90 36 and 37 (the white bowl onto / to the right of the plate) on placements
    LIBERO's sampler draws under seed 900000 (not test inits). The white bowl is 3.5 cm deep:
    the usual pinch 2.2 cm under its rim put the inner fingertip on its floor, the finger
    (not its pad) on the wall, and every grasp slipped; the pinch now keeps the hand
    `rim_floor_clear` over the floor. At 3.45 cm it is no longer pushed to a table zone
    (there was no push route) but picked. The black bowls of the evaluation suites (5 cm)
    keep their pinch height."""
    from srwm.labeling.sources.expert import run_expert
    from srwm.labeling.sources.expert.core import Expert
    from srwm.labeling.sources.expert.skills import grasp

    with sampled_scene("libero_spatial", 0, 900000) as (env, spec):
        ex = Expert(env, spec)
        now = [q.tolist() for _, q, _ in grasp.rim_sides(ex, "akita_black_bowl_1")]
        ex.cfg.rim_floor_clear = -1.0  # the floor clause off: the pinch as it was before it
        assert now == [q.tolist() for _, q, _ in grasp.rim_sides(ex, "akita_black_bowl_1")]

    for task, goal in ((36, "plate_1"), (37, "kitchen_table_plate_right_region")):
        with sampled_scene("libero_90", task, 900000) as (env, spec):
            ex = Expert(env, spec)
            sh = ex.shape("white_bowl_1")
            z_rim = {float(q[2]) for _, q, _ in grasp.rim_sides(ex, "white_bowl_1")}
            assert min(z_rim) > sh.top - ex.cfg.rim_depth + 0.003  # raised over the floor
            ep = run_expert(env, spec, record_states=False)
            assert ep.success, ep.log
            assert not any("grasp of white_bowl_1 failed" in m for m in ep.log), ep.log
            assert env.env._check_success(), goal


@pytest.mark.sim
def test_open_drawer_over_a_narrow_object_is_shut_while_it_is_moved_clear():
    """libero_90 5 ("put the chocolate pudding in the top drawer of the cabinet and close it")
    on a placement LIBERO's sampler draws under seed 900000 (not a test init): the pudding
    (8 cm long, gripped only across) lies where the across grasp puts the hand's long side
    under the open top drawer; the drawer is shut, the pudding set down clear of its path,
    the drawer pulled open again, and the pudding put in."""
    from srwm.labeling.sources.expert import run_expert

    with sampled_scene("libero_90", 5, 900000) as (env, spec):
        ep = run_expert(env, spec, record_states=False)
        assert ep.success, ep.log
        assert "shut wooden_cabinet_1_top_region to make room for chocolate_pudding_1" in ep.log, ep.log
        assert env.env._check_success()
