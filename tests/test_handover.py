"""The hand-over trigger of policy rollouts (`srwm.labeling.handover`) on hand-made signals, no simulator."""

from types import SimpleNamespace

import numpy as np
import pytest

from srwm.labeling.handover import HandoverTrigger


def sig(held=False, pred=False, z=0.9, eef=(0.0, 0.0, 1.0)):
    """One step's signals of a one-leaf task: the target held (both pads), the leaf's truth, target z, hand."""
    return SimpleNamespace(pad_left=np.array([held]), pad_right=np.array([held]), predicate=np.array([pred]),
                           target_pos=np.array([[0.0, 0.0, z]]), eef_pos=np.array(eef, float))


def feed(trigger, frames):
    return [trigger.update(f) for f in frames]


def moving(n, start=0.0, dz=0.0, **kw):
    """n steps of the hand moving 2 cm a step (no stall), the target rising by dz a step while held."""
    return [sig(eef=(start + 0.02 * i, 0, 1), z=0.9 + dz * i, **kw) for i in range(n)]


def test_a_carried_object_let_go_off_its_goal_is_dropped_after_drop_steps():
    t = HandoverTrigger(("dropped",), movable=[True], drop_steps=5)
    out = feed(t, moving(10, dz=0.01, held=True))  # grasped and lifted 9 cm
    assert out[-1] is None
    lost = [sig(eef=(0.3 + 0.02 * i, 0, 1), z=0.95) for i in range(5)]
    out = feed(t, lost)
    assert out[:4] == [None] * 4 and out[4] == "dropped" and t.step == 15
    assert t.onset == 11  # the first step out of the hand: where the rollout diverged (a near_miss anchor)


def test_a_release_onto_the_goal_is_no_drop_and_a_grasp_on_the_table_never_carried_is_none():
    t = HandoverTrigger(("dropped",), movable=[True], drop_steps=3)
    feed(t, moving(10, dz=0.01, held=True))
    assert feed(t, [sig(pred=True, eef=(1 + 0.02 * i, 0, 1)) for i in range(10)])[-1] is None
    t2 = HandoverTrigger(("dropped",), movable=[True], drop_steps=3)
    feed(t2, moving(5, held=True))  # pads on it, never lifted
    assert feed(t2, moving(10, start=1.0))[-1] is None


def test_a_pad_flicker_shorter_than_drop_steps_is_no_drop():
    t = HandoverTrigger(("dropped",), movable=[True], drop_steps=5)
    feed(t, moving(10, dz=0.01, held=True))
    frames = moving(2, start=1.0) + moving(5, start=2.0, held=True)
    assert all(r is None for r in feed(t, frames))


def test_a_fixture_leaf_let_go_is_not_dropped():
    t = HandoverTrigger(("dropped",), movable=[False], drop_steps=2)
    feed(t, moving(10, dz=0.01, held=True))
    assert feed(t, moving(5, start=1.0))[-1] is None


def test_a_leaf_that_held_and_no_longer_does_is_undone():
    t = HandoverTrigger(("leaf_undone",), movable=[True], undone_steps=3)
    feed(t, moving(3, pred=True))
    out = feed(t, moving(3, start=1.0))
    assert out == [None, None, "leaf_undone"] and (t.step, t.onset) == (6, 4)  # undone from step 4 on


def test_stalled_after_stall_steps_without_motion_or_change():
    t = HandoverTrigger(("stalled",), movable=[True], stall_steps=10)
    assert feed(t, moving(20))[-1] is None  # moving: progress
    # arrives at x = 0.4, then jitters by half a millimetre a step for stall_steps steps
    still = [sig(eef=(0.4 + 0.0005 * i, 0, 1)) for i in range(11)]
    out = feed(t, still)
    assert out[-2] is None and out[-1] == "stalled"
    assert (t.step, t.onset) == (31, 21)  # the last step of progress: the arrival at x = 0.4


def test_a_grasp_change_is_progress():
    t = HandoverTrigger(("stalled",), movable=[True], stall_steps=6)
    frames = [sig(eef=(0, 0, 1))] * 4 + [sig(held=True, eef=(0, 0, 1))] * 4
    assert all(r is None for r in feed(t, frames))


def test_only_the_asked_triggers_fire_and_the_first_is_kept():
    t = HandoverTrigger(("leaf_undone",), movable=[True], stall_steps=3, undone_steps=2)
    out = feed(t, [sig(pred=True)] * 3 + [sig()] * 4)  # stalled long before, but not asked for
    assert out[3] is None and out[4] == "leaf_undone" and t.step == 5
    feed(t, moving(5, pred=True))
    assert t.reason == "leaf_undone" and t.step == 5


def test_unknown_trigger_is_refused():
    with pytest.raises(ValueError, match="unknown hand-over trigger 'wobble'"):
        HandoverTrigger(("wobble",), movable=[True])


def test_build_summary_counts_handovers_recoveries_and_failures_per_task():
    from srwm.datasets.build_summary import build_summary

    def rec(index, task, handover=None, failures=(), kept=True, source="policy_rollout"):
        r = dict(episode=dict(index=index, source=source), suite="libero_object", task_id=task, language=f"t{task}",
                 retries=len(failures), success=kept, failures=list(failures),
                 source_info={"handover": handover} if kept else {}, steps=200 if kept else 0)
        if not kept:
            r["dropped"] = failures[-1]["reason"]
        return r

    h = lambda reason, solved=False: dict(step=24, reason=reason, policy_success=solved, recovered=not solved)  # noqa: E731
    failed = dict(attempt=0, placement_seed=3, init_index=None, reason="LeafFailed: could not grasp x",
                  handover=dict(step=40, reason="dropped", policy_success=False, recovered=False))
    records = [rec(0, 0, h("step")), rec(0, 0, h("step")),  # two windows of one source episode
               rec(1, 0, h("stalled"), failures=[failed]),  # failed once, then recovered under the next seed
               rec(2, 0, failures=[failed, failed], kept=False),  # never finished: dropped
               rec(3, 1, h("policy_success", solved=True)),
               rec(4, 2, source="expert")]
    b = build_summary(records, {})
    t0, t1 = b["handovers_by_task"]
    assert (t0["task_id"], t0["episodes"], t0["kept"], t0["attempts"], t0["handovers"]) == (0, 3, 2, 5, 5)
    assert t0["by_reason"] == {"dropped": 3, "stalled": 1, "step": 1}
    assert (t0["recovered"], t0["policy_solved"], t0["failed"]) == (2, 0, 3)
    assert t0["failure_reasons"] == ["LeafFailed: could not grasp x"]
    assert (t1["task_id"], t1["policy_solved"], t1["recovered"], t1["failed"]) == (1, 1, 0, 0)
    assert "handovers_by_task" not in build_summary([rec(4, 2, source="expert")], {})  # earlier builds: no entry
