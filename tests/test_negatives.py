"""Hard-negative construction on bare arrays (execution is covered by the smoke build)."""

import numpy as np
import pytest

from srwm.labeling.negatives import _perturb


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
