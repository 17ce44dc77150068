"""Hard-negative construction on bare arrays (execution is covered by the smoke build)."""

import numpy as np
import pytest

from srwm.labeling.negatives import _perturb, compare_outcomes


def _episode(T=80, close_at=30, open_at=60, index=0):
    rng = np.random.default_rng(index)
    a = rng.uniform(-1, 1, (T, 7))
    a[:, 6] = -1.0
    a[close_at:open_at, 6] = 1.0
    return dict(index=index, actions=a)


H, J, STRIDE = 16, 4, 2


def test_segment_shuffle_permutes_segments():
    ep = _episode()
    a, neg, p = _perturb("segment_shuffle", ep, [], 20, H, J, STRIDE, np.random.default_rng(0))
    perm = p["permutation"]
    assert sorted(perm) == list(range(J)) and perm != list(range(J))
    segs = np.split(ep["actions"][a:a + H], J)
    np.testing.assert_array_equal(neg, np.concatenate([segs[i] for i in perm]))


def test_reversed_approach_grasp_moves_close_before_approach():
    ep = _episode()
    a, neg, p = _perturb("reversed_approach_grasp", ep, [], 0, H, J, STRIDE, np.random.default_rng(1))
    g = p["grasp_onset"]
    assert g == 30 and a % STRIDE == 0 and a < g < a + H
    assert neg.shape == (H, 7) and neg[0, 6] > 0  # the chunk now starts with the closed gripper
    np.testing.assert_array_equal(neg, np.concatenate([ep["actions"][g:a + H], ep["actions"][a:g]]))


def test_release_timing_shifts_open_onset():
    ep = _episode()
    a, neg, p = _perturb("release_timing", ep, [], 0, H, J, STRIDE, np.random.default_rng(2))
    r, d = p["release_onset"], p["delta"]
    assert r == 60 and abs(d) >= 2
    opened = a + int(np.flatnonzero(neg[:, 6] <= 0)[0])
    assert opened == r + d
    np.testing.assert_array_equal(neg[:, :6], ep["actions"][a:a + H, :6])


def test_cross_trajectory_uses_other_episode_or_far_chunk():
    ep, other = _episode(index=0), _episode(T=100, index=1)
    a, neg, p = _perturb("cross_trajectory", ep, [other], 40, H, J, STRIDE, np.random.default_rng(3))
    assert p["source_episode"] == 1
    np.testing.assert_array_equal(neg, other["actions"][p["source_step"]:p["source_step"] + H])
    a, neg, p = _perturb("cross_trajectory", ep, [], 40, H, J, STRIDE, np.random.default_rng(3))
    assert p["source_episode"] == 0 and abs(p["source_step"] - 40) >= H


def test_inadmissible_episode_gives_none():
    ep = _episode(close_at=0, open_at=80)  # never closes / opens inside the episode
    ep["actions"][:, 6] = -1.0
    rng = np.random.default_rng(0)
    assert _perturb("reversed_approach_grasp", ep, [], 0, H, J, STRIDE, rng) is None
    assert _perturb("release_timing", ep, [], 0, H, J, STRIDE, rng) is None
    with pytest.raises(ValueError):
        _perturb("nope", ep, [], 0, H, J, STRIDE, rng)


def test_event_anchors_cover_the_event():
    """segment_shuffle / cross_trajectory sit on the establishment, reversed grasp on the close onset."""
    ep = _episode()
    sat = np.zeros((81, 1), bool)
    sat[50:] = True  # the leaf becomes true at step 50
    ep["signals"] = {"satisfied": sat}
    for kind in ("segment_shuffle", "cross_trajectory"):
        a, neg, p = _perturb(kind, ep, [_episode(T=100, index=1)], 0, H, J, STRIDE, np.random.default_rng(4))
        assert p["event_step"] == 50 and a < 50 < a + H - 1 and a % STRIDE == 0
    a, _, p = _perturb("reversed_approach_grasp", ep, [], 0, H, J, STRIDE, np.random.default_rng(5))
    assert abs((p["grasp_onset"] - a) - H // 4) <= STRIDE  # room after the onset for the fingers to close
    a, neg, p = _perturb("release_timing", ep, [], 0, H, J, STRIDE, np.random.default_rng(6))
    assert abs(p["delta"]) >= H // J  # a boundary sees the shifted release


def _outcome(J=4, L=4, **over):
    o = {}
    for k in ("contact", "grasp"):
        o[k], o[f"{k}_mask"] = np.zeros(J, np.float32), np.ones(J, np.float32)
    for k in ("predicate", "fixture_state", "fixture_joint"):
        o[k], o[f"{k}_mask"] = np.zeros((J, L), np.float32), np.ones((J, L), np.float32)
    o["goal_dist"] = np.full((J, L), 0.2, np.float32)
    for k, v in over.items():
        o[k] = v
    return o


def test_compare_outcomes_sees_what_a_chunk_changes():
    assert compare_outcomes(_outcome(), _outcome()) == []
    c = np.zeros(4, np.float32)
    c[2] = 1  # contact at an intermediate boundary only
    assert compare_outcomes(_outcome(), _outcome(contact=c)) == ["contact"]
    d = np.full((4, 4), 0.2, np.float32)
    d[-1, 0] = 0.15  # 5 cm closer to the goal at the end
    assert compare_outcomes(_outcome(), _outcome(goal_dist=d)) == ["goal_distance"]
    m = np.ones(4, np.float32)
    m[2] = 0  # a masked boundary is not compared
    assert compare_outcomes(_outcome(), _outcome(contact=c, contact_mask=m)) == []


def test_cross_trajectory_never_takes_injected_deviation_steps():
    ep, other = _episode(index=0), _episode(T=100, index=1)
    other["windows"] = [(0, 0, 30), (2, 60, 100)]  # steps 30-59: an injected deviation (no window)
    for s in range(20):
        _, neg, p = _perturb("cross_trajectory", ep, [other], 40, H, J, STRIDE, np.random.default_rng(s))
        st = p["source_step"]
        assert p["source_episode"] == 1 and (st + H <= 30 or st >= 60), st
