"""Event logic and phase FSM on synthetic signal sequences (no simulator)."""

import numpy as np

from srwm.labeling import events as ev
from srwm.labeling.events import EventConfig, establishment, is_legal, label_episode, stable_grasp
from synthetic import ON_PLATE, PICK_PLACE_AND_DRAWER, pick_place_signals, spec_of


def gripper(T: int, close_at: int, open_at: int, closed: float = 0.05, wide: float = 0.08) -> np.ndarray:
    """(T, 2) finger joints: open, closing on the object at `close_at` (3 frames), held,
    the gap widening from `open_at` (6 mm per frame) until wide open."""
    gap = np.full(T, wide)
    for t in range(T):
        if close_at <= t < open_at:
            gap[t] = max(closed, wide - 0.01 * (t - close_at + 1))
        elif t >= open_at:
            gap[t] = min(wide, closed + 0.006 * (t - open_at + 1))
    return np.stack([gap / 2, -gap / 2], axis=1)


def order(ph, frames=None) -> list[int]:
    """Distinct phases in the order they appear (over `frames`, default all)."""
    ph = ph if frames is None else ph[frames]
    return [int(p) for i, p in enumerate(ph) if i == 0 or p != ph[i - 1]]


def test_pick_place_phase_sequence_follows_events():
    spec = spec_of(ON_PLATE)
    sig = pick_place_signals()  # placed (leaf true) at 28 while still held, contact ends at 31
    sig.gripper_qpos = gripper(40, close_at=8, open_at=30)
    lab = label_episode(spec, sig)
    ph = lab.phase
    assert (ph[:8] == ev.APPROACH).all()
    # the first frames of two-pad contact are transient: grasp undefined, not negative
    assert not lab.grasp_mask[8:12].any()
    assert lab.grasp[12] and lab.grasp_mask[12]
    assert ph[12] == ev.GRASP
    assert ev.TRANSPORT in ph[14:24] and ev.ALIGN in ph[22:28]
    # the leaf holds from 28 but the gripper opens only at 30: align, then release
    assert (ph[24:30] == ev.ALIGN).all()
    assert (ph[30:35] == ev.RELEASE).all()
    # complete once let go of for `release_window` frames (contact ended at 31)
    assert (ph[35:] == ev.COMPLETE).all()
    # the reading visits phases in the pick-and-place order
    order = [p for i, p in enumerate(ph) if i == 0 or p != ph[i - 1]]
    assert order == [ev.APPROACH, ev.GRASP, ev.TRANSPORT, ev.ALIGN, ev.RELEASE, ev.COMPLETE]
    assert lab.phase_valid[lab.phase_valid_mask].all()
    # frames next to each phase change are masked
    for t in np.flatnonzero(np.diff(ph)) + 1:
        assert not lab.phase_mask[t] and not lab.phase_mask[t - 1]
    assert lab.phase_mask[3] and lab.phase_mask[18]


def test_without_gripper_signals_release_is_the_grasp_ending_and_held_frames_are_masked():
    """Fallback (no gripper_qpos): align vs release cannot be told apart while the placed
    object is still held, so those frames read align but are masked."""
    sig = pick_place_signals()
    assert sig.gripper_qpos is None
    lab = label_episode(spec_of(ON_PLATE), sig)
    assert (lab.phase[28:31] == ev.ALIGN).all() and not lab.phase_mask[28:31].any()
    assert lab.phase[31] == ev.RELEASE and (lab.phase[35:] == ev.COMPLETE).all()
    assert lab.phase_mask[20] and lab.phase_valid[lab.phase_valid_mask].all()


def test_illegal_jump_is_flagged_invalid():
    assert not is_legal(ev.APPROACH, ev.RELEASE)
    assert is_legal(ev.APPROACH, ev.GRASP) and is_legal(ev.ALIGN, ev.ALIGN)
    spec = spec_of(ON_PLATE)
    sig = pick_place_signals()
    # the object lands on the goal without ever being grasped (e.g. knocked over onto it)
    sig.contact[:] = False
    sig.pad_left[:] = False
    sig.pad_right[:] = False
    sig.satisfied[:] = False
    sig.satisfied[20:, 0] = True
    lab = label_episode(spec, sig)
    assert lab.phase[19] == ev.APPROACH and lab.phase[20] == ev.RELEASE
    assert lab.phase_valid_mask[20] and not lab.phase_valid[20]
    assert lab.phase_valid[1:20].all()


def test_establish_then_violate():
    sat = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [1, 1], [0, 1], [0, 1]], bool)
    mask = np.ones_like(sat)
    est, est_m, pres, pres_m = establishment(sat, mask)
    assert est[2, 0] and est[4, 1] and est.sum() == 2
    assert not est_m[0].any() and est_m[1:].all()
    # preservation is undefined until a leaf has been established
    assert not pres_m[:3, 0].any() and pres_m[3:, 0].all()
    assert not pres_m[:5, 1].any() and pres_m[5:, 1].all()
    # leaf 0 established at t=2, violated at t=5 while leaf 1 is being established:
    assert pres[4, 0] and not pres[5, 0] and not pres[6, 0]
    # establishing leaf 1 is positive even though leaf 0 is violated right after
    assert est[4, 1] and pres[5, 1]


def test_masked_predicate_is_never_a_negative():
    sat = np.array([[0], [1], [1]], bool)
    mask = np.array([[1], [0], [1]], bool)
    est, est_m, pres, pres_m = establishment(sat & mask, mask)
    assert not est_m[1, 0] and not est_m[2, 0]
    assert not est[1:, 0].any()


def test_transient_contact_masked_not_negative():
    sig = pick_place_signals(T=20)
    cfg = EventConfig(grasp_window=5)
    sig.contact[:] = False
    sig.contact[5:8, 0] = True  # three frames of contact: transient
    sig.pad_left[:] = sig.contact
    sig.pad_right[:] = sig.contact
    g, m = stable_grasp(sig, cfg)
    assert not m[5:8, 0].any()
    assert m[:5, 0].all() and m[8:, 0].all() and not g.any()


def test_one_pad_contact_is_negative_grasp():
    sig = pick_place_signals(T=30)
    sig.pad_right[:] = False  # pushing with one finger only
    g, m = stable_grasp(sig, EventConfig())
    assert m[20, 0] and not g[20, 0]


def test_conjunction_needs_all_leaves_and_fixture_phases():
    spec = spec_of(PICK_PLACE_AND_DRAWER)
    T, L = 30, 2
    sig = pick_place_signals(T=T)
    # leaf 0: Open drawer — joint moves 0 -> -0.15 over frames 5..14 while in contact
    joint = np.zeros(T)
    joint[5:15] = np.linspace(0, -0.15, 10)
    joint[15:] = -0.15
    sig.fixture_joint = np.stack([joint, np.full(T, np.nan)], axis=1)
    fstate = np.where(joint < -0.14, 1, np.where(joint > -0.005, 0, -1)).astype(np.int8)
    sig.fixture_state = np.stack([fstate, np.full(T, -2, np.int8)], axis=1)
    sat0 = fstate == 1
    sat1 = np.zeros(T, bool)
    sat1[25:] = True
    sig.satisfied = np.stack([sat0, sat1], axis=1)
    con = np.zeros((T, L), bool)
    con[3:15, 0] = True
    sig.contact = con
    sig.contact_valid = np.ones((T, L), bool)
    sig.pad_left = con.copy()
    sig.pad_right = con.copy()
    sig.target_pos = np.zeros((T, L, 3))
    sig.goal_pos = np.full((T, L, 3), np.nan)
    lab = label_episode(spec, sig)
    assert lab.conjunction_mask.all()
    assert not lab.conjunction[:25].any() and lab.conjunction[25:].all()
    assert lab.phase[3] == ev.INTERACT and ev.TRANSITION in lab.phase[5:14]
    assert (lab.active_leaf[:14] == 0).all()
    # fixture state is masked where the joint is between LIBERO's thresholds
    between = fstate == -1
    assert between.any() and not lab.fixture_state_mask[between, 0].any()
    assert lab.fixture_state_mask[~between, 0].all() and not lab.fixture_state_mask[:, 1].any()
    assert lab.fixture_joint_mask[:, 0].all() and not lab.fixture_joint_mask[:, 1].any()


def test_unsupported_leaf_is_masked_everywhere():
    spec = spec_of(ON_PLATE)
    sig = pick_place_signals()
    sig.predicate_mask = np.zeros_like(sig.satisfied)
    lab = label_episode(spec, sig)
    assert not lab.predicate_mask.any() and not lab.predicate.any()
    assert not lab.establish_mask.any() and not lab.preserve_mask.any()
    assert not lab.conjunction_mask.any() and not lab.phase_mask.any()


def test_regrasp_near_goal_after_carrying_is_align_not_grasp():
    """Predicate flickers and the grasp is re-established at the goal: align, never release->grasp."""
    spec = spec_of(ON_PLATE)
    sig = pick_place_signals(T=50, place_at=28, release_at=45)
    sig.satisfied[30:41, 0] = False  # lifted off the plate again while still held
    sig.pad_left[29:31, 0] = False  # the pads slip for two frames, then hold again
    lab = label_episode(spec, sig)
    assert lab.phase_valid[lab.phase_valid_mask].all()
    assert lab.grasp[36:41].all()
    assert ev.GRASP not in lab.phase[28:45]
    assert (lab.phase[36:41] == ev.ALIGN).all()


# ---- multi-leaf phases (issue 14 item 3) -------------------------------------------------

IN_DRAWER_AND_CLOSE = """
(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language put the bowl in the top drawer and close it)
  (:regions (top_region (:target wooden_cabinet_1)))
  (:fixtures kitchen_table - kitchen_table wooden_cabinet_1 - wooden_cabinet)
  (:objects akita_black_bowl_1 - akita_black_bowl)
  (:goal (And (In akita_black_bowl_1 wooden_cabinet_1_top_region) (Close wooden_cabinet_1_top_region)))
)
"""

IN_DRAWER = """
(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language open the top drawer and put the bowl inside)
  (:regions (top_region (:target wooden_cabinet_1)))
  (:fixtures kitchen_table - kitchen_table wooden_cabinet_1 - wooden_cabinet)
  (:objects akita_black_bowl_1 - akita_black_bowl)
  (:goal (And (In akita_black_bowl_1 wooden_cabinet_1_top_region)))
)
"""


def with_drawer_leaf(sig, touch: np.ndarray, joint: np.ndarray, closed: np.ndarray):
    """Append a fixture leaf (the drawer: contact `touch`, joint `joint`, desired state
    `closed`) to a one-leaf signal sequence, as leaf 1."""
    T = sig.T
    cat = lambda a, b: np.concatenate([a, b[:, None]], axis=1)
    sig.contact = cat(sig.contact, touch)
    sig.contact_valid = cat(sig.contact_valid, np.ones(T, bool))
    sig.pad_left = cat(sig.pad_left, touch)
    sig.pad_right = cat(sig.pad_right, np.zeros(T, bool))  # pushed, not grasped
    sig.satisfied = cat(sig.satisfied, closed)
    sig.target_pos = np.concatenate([sig.target_pos, np.tile([0.5, 0.0, 0.1], (T, 1, 1))], axis=1)
    sig.goal_pos = np.concatenate([sig.goal_pos, np.full((T, 1, 3), np.nan)], axis=1)
    sig.fixture_joint = cat(sig.fixture_joint, joint)
    sig.fixture_state = cat(sig.fixture_state, np.where(closed, 1, -1).astype(np.int8))
    return sig


def test_leaf_established_while_held_stays_active_through_release_and_retreat():
    """`In drawer` holds from 28 while the bowl is still held (and the gripper brushes the
    drawer): the bowl's leaf stays active through the opening (34) and the retreat; only then
    the drawer's leaf, approached, pushed and closed."""
    T = 75
    spec = spec_of(IN_DRAWER_AND_CLOSE)
    sig = pick_place_signals(T=T, place_at=28, release_at=36)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=34)
    touch = np.zeros(T, bool)
    touch[26:34] = True  # brushing the drawer front while lowering the bowl in
    touch[45:58] = True  # pushing it shut
    joint = np.full(T, 0.1)
    joint[47:55] = np.linspace(0.1, 0.0, 8)
    joint[55:] = 0.0
    sig = with_drawer_leaf(sig, touch, joint, closed=np.arange(T) >= 55)
    lab = label_episode(spec, sig)
    ph, act = lab.phase, lab.active_leaf
    held = sig.pad_left[:, 0] & sig.pad_right[:, 0]
    assert (act[:40] == 0).all() and (act[41:58] == 1).all()
    assert not ((ph == ev.APPROACH) & held & (np.arange(T) > 12)).any()
    assert (ph[28:34] == ev.ALIGN).all()  # placed but not yet let go
    assert (ph[34:40] == ev.RELEASE).all()  # gripper opening, pads off at 36, retreat
    assert order(ph, act == 0) == [ev.APPROACH, ev.GRASP, ev.TRANSPORT, ev.ALIGN, ev.RELEASE]
    assert order(ph, slice(40, T)) == [ev.APPROACH, ev.INTERACT, ev.TRANSITION, ev.RELEASE, ev.COMPLETE]
    assert lab.phase_valid[lab.phase_valid_mask].all()


def test_stalled_placement_is_align_not_release():
    """Leaf holds, gripper closed, still in contact, nothing moving for 25 frames: align
    (defined), and release only once the gap widens."""
    T = 65
    sig = pick_place_signals(T=T, place_at=28, release_at=57)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=55)
    lab = label_episode(spec_of(ON_PLATE), sig)
    assert (lab.phase[28:55] == ev.ALIGN).all() and lab.phase_mask[30:53].all()
    assert (lab.phase[55:57] == ev.RELEASE).all() and ev.RELEASE not in lab.phase[:55]
    assert lab.phase_valid[lab.phase_valid_mask].all()


def test_dropped_only_when_the_object_falls():
    T = 40
    spec = spec_of(ON_PLATE)
    # (a) the object falls out of the closed gripper during transport: dropped
    sig = pick_place_signals(T=T, place_at=T, release_at=T)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=T)
    for a in (sig.contact, sig.pad_left, sig.pad_right):
        a[20:, 0] = False
    sig.target_pos[20:, 0, 2] = np.maximum(0.0, 0.05 - 0.025 * np.arange(1, T - 19))
    sig.target_pos[20:, 0, 0] = sig.target_pos[19, 0, 0]
    lab = label_episode(spec, sig)
    assert lab.phase[19] == ev.TRANSPORT and lab.phase[20] == ev.APPROACH
    # (b) the pads slip for four frames, the object stays in the hand: not dropped, masked
    sig = pick_place_signals(T=T)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=30)
    sig.pad_right[18:22, 0] = False
    lab = label_episode(spec, sig)
    assert (lab.phase[18:22] == ev.TRANSPORT).all() and not lab.phase_mask[18:22].any()
    assert ev.APPROACH not in lab.phase[12:]
    # (c) set down (gripper opening) 10 cm short of the goal's centre, then the leaf holds:
    # align and release at the spot where it is put, never transport -> approach
    sig = pick_place_signals(T=T, place_at=33, release_at=31)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=30)
    sig.goal_pos[:, 0, 0] = 0.4
    lab = label_episode(spec, sig)
    trans = list(zip(lab.phase[:-1], lab.phase[1:]))
    assert (ev.TRANSPORT, ev.APPROACH) not in trans
    assert order(lab.phase) == [ev.APPROACH, ev.GRASP, ev.TRANSPORT, ev.ALIGN, ev.RELEASE, ev.COMPLETE]
    assert lab.phase[30] == ev.RELEASE and lab.phase_valid[lab.phase_valid_mask].all()

    # (d) opened in mid-air 5 cm up, far from the goal: the object falls, no spot to align to
    sig = pick_place_signals(T=T, near_at=18, place_at=T, release_at=26)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=25)
    sig.goal_pos[:, 0, 0] = 1.0
    lab = label_episode(spec, sig)
    assert ev.ALIGN not in lab.phase and ev.RELEASE not in lab.phase
    assert lab.phase[25] == ev.TRANSPORT and (lab.phase[26:] == ev.APPROACH).all()


def drawer_then_bowl(T: int = 110):
    """One `In drawer` leaf; the drawer must be opened first: the gripper closes on the handle
    at 15-19, pulls 20-39 (the goal site, on the drawer, moves 5 mm a frame), lets go at 40-44,
    goes to the bowl, grasps it at 60 and puts it in (placed at 88, let go at 90)."""
    sig = pick_place_signals(T=T, grasp_at=60, lift_at=66, near_at=76, place_at=88, release_at=92)
    sig.gripper_qpos = gripper(T, close_at=60, open_at=90)
    goal = np.tile([0.3, 0.0, 0.0], (T, 1))
    goal[20:40, 0] = 0.3 - 0.005 * np.arange(1, 21)
    goal[40:, 0] = 0.2
    sig.goal_pos[:, 0] = goal
    handle = np.array([0.3, 0.2, 0.1])
    eef = sig.eef_pos
    eef[:15] = handle + np.linspace([0.0, 0.3, 0.2], [0.0, 0.0, 0.0], 15)
    eef[15:20] = handle
    eef[20:40] = handle + (goal[20:40] - goal[19])
    eef[40:45] = eef[39]
    eef[45:60] = np.linspace(eef[39], sig.eef_pos[60], 15)
    return sig


def test_implicit_drawer_opening_is_interaction_of_the_leaf_it_serves():
    spec = spec_of(IN_DRAWER)
    sig = drawer_then_bowl()
    lab = label_episode(spec, sig)
    ph = lab.phase
    assert (lab.active_leaf == 0).all()
    assert (ph[15:20] == ev.INTERACT).all() and (ph[20:40] == ev.TRANSITION).all()
    assert (ph[40:45] == ev.INTERACT).all() and ev.APPROACH not in ph[15:45]
    assert order(ph) == [ev.APPROACH, ev.INTERACT, ev.TRANSITION, ev.INTERACT, ev.APPROACH, ev.GRASP,
                         ev.TRANSPORT, ev.ALIGN, ev.RELEASE, ev.COMPLETE]
    assert lab.phase_valid[lab.phase_valid_mask].all()
    # the same reading from explicit signals of the drawer (its contact and joint)
    T = sig.T
    sig.goal_pos[:] = sig.goal_pos[:1]
    contact = np.zeros((T, 1), bool)
    contact[15:45] = True
    joint = np.zeros((T, 1))
    joint[20:40, 0] = 0.005 * np.arange(1, 21)
    joint[40:] = 0.1
    sig.goal_contact, sig.goal_joint = contact, joint
    lab2 = label_episode(spec, sig)
    assert (lab2.phase[15:45] == ph[15:45]).all() and order(lab2.phase) == order(ph)


def test_drawer_opened_for_the_object_serves_its_leaf_not_the_close_leaf():
    """In + Close on one drawer, closed at the start: opening it is the `In` leaf's work (the
    close leaf's own contact and joint say so), closing it afterwards is the close leaf's."""
    T = 130
    spec = spec_of(IN_DRAWER_AND_CLOSE)
    sig = drawer_then_bowl(T)
    sig.goal_pos[:] = sig.goal_pos[:1]
    touch = np.zeros(T, bool)
    touch[15:45] = True
    touch[110:122] = True
    joint = np.zeros(T)
    joint[20:40] = 0.005 * np.arange(1, 21)
    joint[40:112] = 0.1
    joint[112:120] = np.linspace(0.1, 0.0, 8)
    sig = with_drawer_leaf(sig, touch, joint, closed=joint <= 0.0)
    lab = label_episode(spec, sig)
    ph, act = lab.phase, lab.active_leaf
    assert (act[:95] == 0).all() and (act[110:] == 1).all()
    assert (ph[15:20] == ev.INTERACT).all() and (ph[20:40] == ev.TRANSITION).all()
    assert order(ph, slice(100, T)) == [ev.APPROACH, ev.INTERACT, ev.TRANSITION, ev.RELEASE, ev.COMPLETE]
    assert lab.phase_valid[lab.phase_valid_mask].all()


def test_optional_signals_stack_to_none_when_a_frame_lacks_them():
    sig = pick_place_signals(T=3)
    frames = [type("F", (), {k: v[t] for k, v in vars(sig).items() if v is not None})() for t in range(3)]
    st = ev.EpisodeSignals.stack(frames)
    assert st.gripper_qpos is None and st.goal_contact is None and st.contact.shape == (3, 1)
    for f in frames:
        f.gripper_qpos = np.array([0.04, -0.04])
    assert ev.EpisodeSignals.stack(frames).gripper_qpos.shape == (3, 2)


def test_complete_once_the_gripper_has_opened_even_if_a_finger_still_rests_on_the_object():
    """The episode ends with the gripper wide open but one finger still against the placed
    object: complete once the opening is over, and it stays complete."""
    T = 45
    sig = pick_place_signals(T=T, place_at=28, release_at=T)
    sig.gripper_qpos = gripper(T, close_at=8, open_at=30)
    sig.pad_right[32:, 0] = False
    lab = label_episode(spec_of(ON_PLATE), sig)
    assert (lab.phase[30:35] == ev.RELEASE).all() and (lab.phase[35:] == ev.COMPLETE).all()
