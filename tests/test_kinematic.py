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


def _expert_like(rng, T=120):
    """A smooth reach-grasp-lift-release trajectory (T, 7) with small jitter, like the expert's chunks."""
    t = np.linspace(0, 1, T)[:, None]
    arm = np.concatenate([np.sin(2 * np.pi * (t * rng.uniform(0.5, 1.5, 6) + rng.uniform(0, 1, 6))) * 0.6,
                          ], 1) + rng.normal(0, 0.02, (T, 6))
    grip = np.where((t[:, 0] > 0.3) & (t[:, 0] < 0.8), 1.0, -1.0)
    return np.concatenate([arm, grip[:, None]], 1)


def test_matched_negatives_leave_the_kinematic_scorer_near_chance():
    from srwm.labeling.kinematic import match_kinematics
    from srwm.labeling.negatives import _perturb

    rng = np.random.default_rng(0)
    eps = [{"index": i, "actions": _expert_like(rng), "signals": {}} for i in range(8)]
    before, after, hows = {}, {}, {}
    for ep in eps:
        others = [o for o in eps if o is not ep]
        acts = ep["actions"]

        def fit(a, neg):
            return match_kinematics(neg, acts[a:a + 16], acts[a - 1] if a else np.zeros(7), rng)

        for kind in ("segment_shuffle", "reversed_approach_grasp", "cross_trajectory", "release_timing"):
            for _ in range(8):
                a0 = int(rng.integers(1, 100))
                state = rng.bit_generator.state
                raw = _perturb(kind, ep, others, a0, 16, 4, 2, rng)
                rng.bit_generator.state = state
                got = _perturb(kind, ep, others, a0, 16, 4, 2, rng, fit)
                if got is None:
                    continue
                a, out, params = got
                pos, prev = acts[a:a + 16], acts[a - 1]
                info = params["kinematics"]
                hows.setdefault(kind, []).append(info["how"])
                if kind in ("reversed_approach_grasp", "release_timing"):  # the gripper command as constructed
                    np.testing.assert_array_equal(out[:, 6], raw[1][:, 6])
                if info["how"] != "unreachable":
                    assert abs(info["tv_after"] - info["target"]) < 1e-3 * info["target"]
                    limit = np.abs(np.diff(np.vstack([prev[None], pos])[:, :6], axis=0)).max(0)
                    assert (np.abs(out[0, :6] - prev[:6]) <= limit * 1.01 + 1e-6).all()  # continuous with the past
                before.setdefault(kind, []).append(prefers_positive(pos, raw[1], prev))
                after.setdefault(kind, []).append(prefers_positive(pos, out, prev))
    assert np.mean(before["segment_shuffle"]) > 0.8 and np.mean(before["cross_trajectory"]) > 0.8  # the seam ...
    for kind in ("segment_shuffle", "cross_trajectory", "release_timing"):  # ... is gone
        v = after[kind]
        assert len(v) >= 20 and 0.35 <= np.mean(v) <= 0.65, (kind, np.mean(v), len(v), hows[kind])
    # closing before the approach adds two gripper switches the arm can rarely make up for: better, not chance
    assert np.mean(after["reversed_approach_grasp"]) < np.mean(before["reversed_approach_grasp"])
    assert "unreachable" in hows["reversed_approach_grasp"]
