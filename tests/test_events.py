"""Event logic and phase FSM on synthetic signal sequences (no simulator)."""

import numpy as np

from srwm.labeling import events as ev
from srwm.labeling.events import EventConfig, establishment, is_legal, label_episode, stable_grasp
from synthetic import ON_PLATE, PICK_PLACE_AND_DRAWER, pick_place_signals, spec_of


def test_pick_place_phase_sequence_follows_events():
    spec = spec_of(ON_PLATE)
    sig = pick_place_signals()
    lab = label_episode(spec, sig)
    ph = lab.phase
    assert (ph[:8] == ev.APPROACH).all()
    # the first frames of two-pad contact are transient: grasp undefined, not negative
    assert not lab.grasp_mask[8:12].any()
    assert lab.grasp[12] and lab.grasp_mask[12]
    assert ph[12] == ev.GRASP
    assert ev.TRANSPORT in ph[14:24] and ev.ALIGN in ph[22:28]
    assert (ph[28:32] == ev.RELEASE).all()
    assert (ph[32:] == ev.COMPLETE).all()
    # the reading visits phases in the pick-and-place order
    order = [p for i, p in enumerate(ph) if i == 0 or p != ph[i - 1]]
    assert order == [ev.APPROACH, ev.GRASP, ev.TRANSPORT, ev.ALIGN, ev.RELEASE, ev.COMPLETE]
    assert lab.phase_valid[lab.phase_valid_mask].all()
    # frames next to each phase change are masked
    for t in np.flatnonzero(np.diff(ph)) + 1:
        assert not lab.phase_mask[t] and not lab.phase_mask[t - 1]
    assert lab.phase_mask[3] and lab.phase_mask[18]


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
