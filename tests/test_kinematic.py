"""The kinematic shortcut scorer: prefers the chunk whose actions change least after the executed past."""

import numpy as np

from srwm.labeling.kinematic import prefers_positive, rank_acc_by_type, total_variation


def test_total_variation_counts_the_step_from_the_last_executed_action():
    prev = np.zeros(7)
    chunk = np.zeros((4, 7))
    chunk[:, 0] = [0.5, 0.5, 0.5, 0.5]
    assert total_variation(chunk, prev) == 0.5  # the jump from the executed action, then flat
    chunk[2, 6] = 1.0
    assert total_variation(chunk, prev) == 2.5  # a gripper blip up and down adds 2


def test_rank_acc_separates_a_seamed_shuffle_and_ties_a_same_motion_pair():
    pos = np.tile(np.linspace(0, 1, 8)[:, None], (1, 7))  # a smooth ramp
    shuffled = np.concatenate([pos[4:], pos[:4]])  # segments swapped: a seam, and a jump from the past
    rows = [dict(type="segment_shuffle", episode_index=0, anchor_step=1, positive_actions=pos.ravel(), actions=shuffled.ravel()),
            dict(type="release_timing", episode_index=0, anchor_step=1, positive_actions=pos.ravel(), actions=pos.ravel())]
    executed = {0: np.zeros((10, 7))}
    out = rank_acc_by_type(rows, executed)
    assert out == {"segment_shuffle": (1.0, 1), "release_timing": (0.5, 1)}
    assert prefers_positive(shuffled, pos, np.zeros(7)) == 0.0


def test_the_batched_scorer_agrees_with_the_pairwise_one():
    import torch

    from srwm.labeling.kinematic import prefers_positive_batch

    rng = np.random.default_rng(0)
    pos, negs, prev = rng.normal(size=(3, 16, 7)), rng.normal(size=(3, 4, 16, 7)), rng.normal(size=(3, 7))
    negs[1, 2] = pos[1]  # a tie
    got = prefers_positive_batch(torch.tensor(pos), torch.tensor(negs), torch.tensor(prev)).numpy()
    want = [[prefers_positive(pos[b], negs[b, k], prev[b]) for k in range(4)] for b in range(3)]
    np.testing.assert_array_equal(got, want)
    assert got[1, 2] == 0.5
