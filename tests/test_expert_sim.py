"""The scripted expert solves one task of each LIBERO goal form (real simulator, no cameras)."""

import numpy as np
import pytest

from srwm.labeling.sources.expert import solve_task as expert_episode

# (suite, task id, goal form). Not yet solved by the expert, so claimed by no test (issue 3):
# the wine-rack top slot (libero_goal 9) and the microwave's closed-above heating region
# (libero_10 9, needs a side entry through the door).
GOAL_FORMS = [
    ("libero_spatial", 0, "on object (bowl on plate)"),
    ("libero_object", 1, "in basket"),
    ("libero_goal", 1, "on stove cook region"),
    ("libero_goal", 2, "on cabinet top"),
    ("libero_goal", 0, "open drawer"),
    ("libero_goal", 3, "open drawer then in drawer"),
    ("libero_goal", 7, "turn on stove"),
    ("libero_goal", 6, "on object (cream cheese in bowl)"),
    ("libero_goal", 5, "push plate to a table zone"),
    ("libero_10", 3, "in drawer then close drawer"),
    ("libero_10", 5, "in desk caddy"),
]


@pytest.mark.sim
@pytest.mark.parametrize("suite,task_id,form", GOAL_FORMS, ids=[f[2] for f in GOAL_FORMS])
def test_expert_goal_form(suite, task_id, form):
    env, spec, _, ep = expert_episode(suite, task_id)
    try:
        assert ep.success, f"{suite}/{task_id} ({form}) failed: {ep.log}"
        assert env.env._check_success()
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
