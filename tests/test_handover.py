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


# ---- phase_backward: the labeler's own phase reading (events.label_episode) of the steps seen so far ----

def episode(eef, tgt, pads, gap, sat=None, goal=(0.3, 0.0, 0.0)):
    """A one-leaf episode's stacked signals: hand (T, 3), target (T, 3), both pads (T,), finger gap (T,)."""
    from srwm.labeling.events import EpisodeSignals

    T = len(eef)
    pads = np.asarray(pads, bool).reshape(T, 1)
    sat = np.zeros((T, 1), bool) if sat is None else np.asarray(sat, bool).reshape(T, 1)
    gap = np.asarray(gap, float)
    return EpisodeSignals(contact=pads.copy(), contact_valid=np.ones((T, 1), bool), pad_left=pads.copy(),
                          pad_right=pads.copy(), satisfied=sat, target_pos=np.asarray(tgt, float).reshape(T, 1, 3),
                          goal_pos=np.tile(np.array(goal, float), (T, 1, 1)), fixture_joint=np.full((T, 1), np.nan),
                          fixture_state=np.full((T, 1), -2, np.int8), eef_pos=np.asarray(eef, float),
                          predicate_mask=np.ones((T, 1), bool), gripper_qpos=np.stack([gap / 2, -gap / 2], 1))


def steps(ep):
    """The per-step signals the trigger is fed (a FrameSignals' fields; `predicate` = the leaf's truth)."""
    from dataclasses import fields

    from srwm.labeling.events import EpisodeSignals

    names = [f.name for f in fields(EpisodeSignals) if getattr(ep, f.name) is not None]
    return [SimpleNamespace(predicate=ep.satisfied[t], **{k: getattr(ep, k)[t] for k in names}) for t in range(ep.T)]


def gap_of(T, close_at, open_at=None, closed=0.05, wide=0.08):
    """Finger gap: open, closing from `close_at` (1 cm a step), held, opening from `open_at` (6 mm a step)."""
    g = np.full(T, wide)
    for t in range(T):
        if t >= close_at and (open_at is None or t < open_at):
            g[t] = max(closed, wide - 0.01 * (t - close_at + 1))
        elif open_at is not None and t >= open_at:
            g[t] = min(wide, closed + 0.006 * (t - open_at + 1))
    return g


def let_go(T=45, grasp_at=8, open_at=20):
    """Down onto the target, both pads on from `grasp_at`, the hand opens at `open_at` before any lift and rises."""
    eef, tgt, pads = np.zeros((T, 3)), np.zeros((T, 3)), np.zeros(T, bool)
    for t in range(T):
        eef[t] = [0, 0, max(0.01, 0.2 - 0.025 * t)] if t < open_at else [0, 0, 0.01 + 0.01 * (t - open_at + 1)]
        pads[t] = grasp_at <= t < open_at
    return episode(eef, tgt, pads, gap_of(T, grasp_at, open_at))


def carry(T=60, grasp_at=8, lift_at=14, path=None, drop_at=None, place_at=None, release_at=None, knock_at=None):
    """Grasped at the origin from `grasp_at`, lifted 5 cm at `lift_at` and carried along x = path(t); then
    `drop_at`: let go in mid-air (it falls, the hand stays), or `place_at` / `release_at`: lowered onto the goal
    (x = 0.3: the leaf holds) and let go; `knock_at`: the placed target pushed off its goal (the leaf lost)."""
    eef, tgt, pads, sat = np.zeros((T, 3)), np.zeros((T, 3)), np.zeros(T, bool), np.zeros(T, bool)
    end = drop_at or release_at or T
    for t in range(T):
        if t < grasp_at:
            eef[t] = [0, 0, 0.2 - 0.024 * t]
        elif t < end:
            z = 0.05 if t >= lift_at and (place_at is None or t < place_at) else 0.0
            tgt[t] = [path(t) if t >= lift_at else 0.0, 0, z]
            eef[t], pads[t] = tgt[t] + [0, 0, 0.01], True
        else:
            x = tgt[end - 1, 0] + (0.2 if knock_at is not None and t >= knock_at else 0.0)
            tgt[t] = [x, 0, 0.0 if drop_at is None else max(0.0, 0.05 - 0.02 * (t - end + 1))]
            eef[t] = [tgt[end - 1, 0], 0, 0.06 + (0.02 * (t - end + 1) if drop_at is None else 0.0)]
    if place_at is not None:
        sat[place_at:knock_at] = True
    return episode(eef, tgt, pads, gap_of(T, grasp_at, end), sat)


def to_goal(t):
    return min(0.3, 0.03 * (t - 14))


def run(ep, triggers, **kw):
    from synthetic import ON_PLATE, spec_of

    t = HandoverTrigger(triggers, movable=[True], spec=spec_of(ON_PLATE), **kw)
    for s in steps(ep):
        if t.update(s):
            break
    return t


def test_phase_backward_reads_the_phase_the_labeler_reads_on_the_same_steps():
    from srwm.labeling.events import label_episode
    from synthetic import ON_PLATE, spec_of

    ep = carry(T=50, path=to_goal, place_at=26, release_at=29)
    t = run(ep, ("phase_backward",))
    assert t.reason is None
    phase, active = t.phases()
    lab = label_episode(spec_of(ON_PLATE), ep)
    assert np.array_equal(phase, lab.phase) and np.array_equal(active, lab.active_leaf)
    # a clean pick and place: approach, grasp, transport, align, release, complete, never back
    from srwm.labeling.handover import PLAN_RANK

    assert (np.diff([PLAN_RANK[int(p)] for p in phase]) >= 0).all() and phase[-1] == 5


def test_a_grasp_let_go_before_the_lift_goes_back_and_fires_phase_backward_not_dropped():
    from srwm.labeling.phases import APPROACH, GRASP, RELEASE

    ep = let_go()
    t = run(ep, ("phase_backward", "dropped"), backward_steps=10)
    phase, _ = t.phases()
    # the labeler: grasp from step 13, a set-down where it lay (release) from 21, approach again from 26
    assert phase[12] == GRASP and phase[20] == RELEASE and (phase[25:] == APPROACH).all() and phase[24] == RELEASE
    assert (t.reason, t.onset, t.step) == ("phase_backward", 26, 35)  # 10 steps below release: 26..35
    assert run(ep, ("dropped",)).reason is None  # never carried: no drop


def test_a_target_carried_away_from_its_goal_fires_phase_backward_and_a_short_excursion_does_not():
    from srwm.labeling.phases import ALIGN, TRANSPORT

    away = run(carry(path=lambda t: to_goal(t) if t < 30 else max(0.1, 0.3 - 0.03 * (t - 29))), ("phase_backward",))
    phase, _ = away.phases()
    assert phase[30] == ALIGN and (phase[31:] == TRANSPORT).all()
    assert (away.reason, away.onset, away.step) == ("phase_backward", 32, 41)
    brief = carry(path=lambda t: 0.2 if 30 <= t < 36 else to_goal(t))  # out of the goal's radius, steps 31..36
    assert run(brief, ("phase_backward",)).reason is None
    six = run(brief, ("phase_backward",), backward_steps=6)  # the same excursion is a regression of 6 steps
    assert (six.reason, six.onset, six.step) == ("phase_backward", 31, 36)


def test_a_drop_and_an_undone_leaf_go_back_in_phase_but_are_theirs_not_phase_backward():
    from srwm.labeling.handover import PLAN_RANK

    drop = carry(T=50, path=to_goal, drop_at=20)
    t = run(drop, ("phase_backward",))
    phase, _ = t.phases()
    assert PLAN_RANK[int(phase[19])] == 2 and (phase[20:] == 0).all()  # transport -> approach for 30 steps
    assert t.reason is None
    both = run(drop, ("phase_backward", "dropped"))
    assert (both.reason, both.onset, both.step) == ("dropped", 21, 25)

    knocked = carry(T=70, path=to_goal, place_at=26, release_at=29, knock_at=45)
    t = run(knocked, ("phase_backward",))
    phase, _ = t.phases()
    assert phase[44] == 5 and (phase[46:] < 5).all()  # complete, then back once the leaf no longer holds
    assert t.reason is None
    assert run(knocked, ("phase_backward", "leaf_undone")).reason == "leaf_undone"


def test_phase_backward_needs_the_task_spec():
    with pytest.raises(ValueError, match="needs the TaskSpec"):
        HandoverTrigger(("phase_backward",), movable=[True])


# ---- wrong_contact: both pads on an object that is no role of a due leaf ----

DISTRACTOR = """
(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language put the bowl on the plate)
  (:fixtures kitchen_table - kitchen_table)
  (:objects akita_black_bowl_1 - akita_black_bowl plate_1 - plate ketchup_1 - ketchup)
  (:goal (And (On akita_black_bowl_1 plate_1)))
)
"""


def osig(pads, pred=(False,), n=1):
    """n steps of a task's signals with both pads on the objects `pads` (O,) and the leaves' truth `pred`."""
    L = len(pred)
    s = SimpleNamespace(pad_left=np.zeros(L, bool), pad_right=np.zeros(L, bool), predicate=np.array(pred, bool),
                        target_pos=np.zeros((L, 3)), eef_pos=np.zeros(3), object_pads=np.array(pads, bool))
    return [s] * n


def contact_trigger(text=DISTRACTOR, before=None, **kw):
    from srwm.labeling.handover import object_roles
    from synthetic import spec_of

    spec = spec_of(text)
    target, goal = object_roles(spec, list(spec.objects))
    return HandoverTrigger(("wrong_contact",), movable=[True] * spec.n_leaves, object_target=target,
                           object_goal=goal, before=before, **kw)


def test_object_roles_name_each_objects_target_and_goal_leaves():
    from srwm.labeling.handover import object_roles
    from synthetic import PICK_PLACE_AND_DRAWER, spec_of

    target, goal = object_roles(spec_of(DISTRACTOR), ["akita_black_bowl_1", "plate_1", "ketchup_1"])
    assert target.tolist() == [[True], [False], [False]] and goal.tolist() == [[False], [True], [False]]
    # a goal region belongs to a fixture, which is no object: the bowl is leaf 1's target, the plate nothing
    target, goal = object_roles(spec_of(PICK_PLACE_AND_DRAWER), ["akita_black_bowl_1", "plate_1"])
    assert target.tolist() == [[False, True], [False, False]] and not goal.any()


def test_both_pads_on_a_distractor_for_wrong_steps_fire_wrong_contact_from_its_first_step():
    t = contact_trigger(wrong_steps=5)
    out = feed(t, osig([0, 0, 0], n=3) + osig([0, 0, 1], n=5))
    assert out[:7] == [None] * 7 and out[7] == "wrong_contact"
    assert (t.onset, t.step) == (4, 8)  # the first step both pads were on the ketchup


def test_no_wrong_contact_on_the_target_its_goal_one_short_touch_or_a_grasp_going_on_after_the_place():
    t = contact_trigger(wrong_steps=5)
    frames = osig([1, 0, 0], n=20) + osig([0, 1, 0], n=20) + osig([0, 0, 1], n=4) + osig([0, 0, 0]) \
        + osig([0, 0, 1], n=4)
    assert all(r is None for r in feed(t, frames))
    # a grasp of the target that began while its leaf was due goes on once it holds (the release)
    t = contact_trigger(wrong_steps=5)
    assert all(r is None for r in feed(t, osig([1, 0, 0], n=10) + osig([1, 0, 0], pred=(True,), n=10)))
    # but a new grasp of it once its leaf holds is out of order
    out = feed(t, osig([0, 0, 0], pred=(True,)) + osig([1, 0, 0], pred=(True,), n=5))
    assert out[-1] == "wrong_contact" and t.onset == 22


def test_the_target_of_a_leaf_that_waits_for_another_is_a_wrong_contact_until_that_one_holds():
    from synthetic import PICK_PLACE_AND_DRAWER

    before = [[False, False], [True, False]]  # the bowl goes in (leaf 1) once the drawer is open (leaf 0)
    t = contact_trigger(PICK_PLACE_AND_DRAWER, before=before, wrong_steps=3)
    assert feed(t, osig([1, 0], pred=(False, False), n=3))[-1] == "wrong_contact" and t.onset == 1
    t = contact_trigger(PICK_PLACE_AND_DRAWER, before=before, wrong_steps=3)
    assert all(r is None for r in feed(t, osig([1, 0], pred=(True, False), n=10)))
    t = contact_trigger(PICK_PLACE_AND_DRAWER, wrong_steps=3)  # no prerequisites: any order
    assert all(r is None for r in feed(t, osig([1, 0], pred=(False, False), n=10)))


def test_wrong_contact_needs_the_roles_and_the_object_pads():
    with pytest.raises(ValueError, match="needs each object's roles"):
        HandoverTrigger(("wrong_contact",), movable=[True])
    t = contact_trigger()
    with pytest.raises(ValueError, match="object_pads"):
        t.update(sig())


def test_leaf_prerequisites_are_the_expert_planners_dependencies():
    from srwm.labeling.sources.handover import leaf_prerequisites
    from synthetic import ON_PLATE, PICK_PLACE_AND_DRAWER, spec_of

    assert leaf_prerequisites(spec_of(PICK_PLACE_AND_DRAWER)).tolist() == [[False, False], [True, False]]
    assert leaf_prerequisites(spec_of(ON_PLATE)).tolist() == [[False]]
