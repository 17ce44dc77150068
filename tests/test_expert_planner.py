"""The expert's planner and config on parsed TaskSpecs (no simulator)."""

import dataclasses

import pytest

from srwm.labeling.sources.env import task_bddl
from srwm.labeling.sources.expert import ExpertConfig, LeafFailed, load_spec, plan_order


def spec_of(suite, task_id):
    return load_spec(task_bddl(suite, task_id)[0])


def kinds(steps):
    return [(s.kind, s.target, s.implicit) for s in steps]


def test_stack_is_built_bottom_up():
    # "stack the left bowl on the right bowl and place them in the tray": BDDL lists the stack
    # first; the bowl that goes into the tray must move before the other is put on it
    spec = spec_of("libero_90", 63)
    assert [lf.target for lf in spec.goal_leaves] == ["akita_black_bowl_1", "akita_black_bowl_2"]
    steps = plan_order(spec)
    assert [(s.target, s.goal) for s in steps] == [
        ("akita_black_bowl_2", "wooden_tray_1_contain_region"), ("akita_black_bowl_1", "akita_black_bowl_2")]
    # in BDDL order when asked
    assert [s.target for s in plan_order(spec, ordered=False)] == ["akita_black_bowl_1", "akita_black_bowl_2"]


def test_container_opened_before_in_and_shut_after():
    # libero_10 task 3 lists (Close drawer) before (In bowl drawer)
    spec = spec_of("libero_10", 3)
    assert [lf.predicate for lf in spec.goal_leaves] == ["close", "in"]
    region = "white_cabinet_1_bottom_region"
    assert kinds(plan_order(spec)) == [("open", region, True), ("pick_place", "akita_black_bowl_1", False),
                                       ("close", region, False)]
    # BDDL order: the close comes first; only the re-check can then fix it (see test_expert_sim)
    assert kinds(plan_order(spec, ordered=False)) == [("close", region, False), ("open", region, True),
                                                      ("pick_place", "akita_black_bowl_1", False)]


def test_door_shut_after_the_object_is_released_inside():
    spec = spec_of("libero_10", 9)  # mug into the microwave, then close it
    reversed_spec = dataclasses.replace(spec, goal_leaves=tuple(reversed(spec.goal_leaves)))
    for sp in (spec, reversed_spec):
        assert [s.kind for s in plan_order(sp)] == ["open", "pick_place", "close"]


def test_explicit_open_covers_the_implicit_one_and_turnon_goes_first():
    spec = spec_of("libero_goal", 3)
    steps = plan_order(spec)
    assert [s.kind for s in steps] == ["open", "pick_place"]
    steps = plan_order(spec_of("libero_10", 8))  # turn on the stove, both moka pots on it
    assert steps[0].kind == "turnon" and [s.kind for s in steps[1:]] == ["pick_place", "pick_place"]
    # close the bottom drawer and open the top one: shut first -- the open top drawer would hang
    # over the bottom one's front, where the hand pushes it (rank alone would open first)
    spec = spec_of("libero_90", 23)
    assert [s.kind for s in plan_order(spec)] == ["close", "open"]
    assert [s.kind for s in plan_order(spec, ordered=False)] == ["close", "open"]  # BDDL order
    from srwm.labeling.sources.expert.planner import order_steps, steps_of
    flipped = dataclasses.replace(spec, goal_leaves=spec.goal_leaves[::-1])
    assert [s.kind for s in order_steps(flipped, steps_of(flipped))] == ["close", "open"]


def test_unsupported_leaves_raise_one_error_with_the_reason():
    spec = spec_of("libero_goal", 7)
    lf = spec.goal_leaves[0]
    with pytest.raises(LeafFailed, match="unsupported leaf up"):
        plan_order(dataclasses.replace(spec, goal_leaves=(dataclasses.replace(lf, predicate="up", kind="unary"),)))
    with pytest.raises(LeafFailed, match="negated"):
        plan_order(dataclasses.replace(spec, goal_leaves=(dataclasses.replace(lf, desired=False),)))


def test_config_hash_is_stable_and_manifest_keys_are_checked():
    a, b = ExpertConfig(), ExpertConfig.from_dict({})
    assert a.hash() == b.hash() and len(a.hash()) == 64
    c = ExpertConfig.from_dict({"max_redos": 3, "order_leaves": False, "v_max": 1})
    assert c.max_redos == 3 and c.order_leaves is False and c.v_max == 1.0 and c.hash() != a.hash()
    assert ExpertConfig.from_dict(c.to_dict()).hash() == c.hash()
    with pytest.raises(ValueError, match="unknown ExpertConfig key"):
        ExpertConfig.from_dict({"vmax": 1.0})
    with pytest.raises(ValueError, match="max_redos must be an integer"):
        ExpertConfig.from_dict({"max_redos": 1.5})
    with pytest.raises(ValueError, match="order_leaves must be true or false"):
        ExpertConfig.from_dict({"order_leaves": 1})
    # a list field (the side entry's hand pitches): a TOML array in, a tuple held, the same hash back
    t = ExpertConfig.from_dict({"side_tilts_deg": [45, 60]})
    assert t.side_tilts_deg == (45.0, 60.0) and t.hash() != a.hash()
    assert ExpertConfig.from_dict(t.to_dict()).hash() == t.hash()
    for bad in (45, [], [45, "60"], [True]):
        with pytest.raises(ValueError, match="side_tilts_deg must be a non-empty list of numbers"):
            ExpertConfig.from_dict({"side_tilts_deg": bad})
