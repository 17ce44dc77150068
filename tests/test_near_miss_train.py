"""near_miss rows in training (issue 23), without a simulator: a near_miss row's negative is the dataset's own
chunk at its anchor (the policy's, in a policy_rollout episode's deviation window) and its positive the scripted
expert's chunk (`positive_actions`, `pos_*` outcomes). The windows put that positive in the slot with its
outcomes; the ranking loss, validation's per-type RankAcc and the kinematic scorer read the pair reversed (the
slot is the positive, the window's chunk the negative); the window's chunk is never an FM target there; every
other type keeps its place (positive anchors only) and a batch without a near_miss slot is left as it was."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from srwm.datasets.schema import NEGATIVE_TYPES
from srwm.datasets.windows import WindowConfig, WindowError, anchors, negative_slots, read_negatives
from srwm.model.config import cpu_config
from srwm.model.losses import ranking_loss
from srwm.train.metrics import MetricAccumulator, ranking_pairs
from srwm.train.validate import kinematic_preferences, ranking_view

NM = NEGATIVE_TYPES.index("near_miss")
SHUF = NEGATIVE_TYPES.index("segment_shuffle")


def _cfg():
    return WindowConfig.from_model_config(cpu_config())  # T = 2, J = 4, H = 16 control steps, 2 frames a segment


def _row(cfg, kind, episode, frame, neg, pos, seed):
    """A negatives.parquet row of `kind` with distinct neg_* / pos_* outcomes (pos_contact 1, neg_contact 0)."""
    J, L = cfg.num_segments, cfg.max_leaves
    rng = np.random.default_rng(seed)
    r = dict(episode_index=episode, type=kind, anchor_frame=frame, anchor_step=2 * frame, stride=2,
             chunk=cfg.chunk_len, segments=J, boundaries=cfg.time_base.boundaries(), executed=True,
             same_outcome=False, actions=neg.reshape(-1).tolist(), positive_actions=pos.reshape(-1).tolist())
    for tag, v in (("pos", 1.0), ("neg", 0.0)):
        r[f"{tag}_contact"], r[f"{tag}_contact_mask"] = [v] * J, [1.0] * J
        r[f"{tag}_grasp"], r[f"{tag}_grasp_mask"] = [v] * J, [1.0] * J
        r[f"{tag}_predicate"] = rng.integers(0, 2, J * L).astype(float).tolist()
        r[f"{tag}_predicate_mask"] = [1.0] * (J * L)
    return r


def _write(tmp_path, rows):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "negatives.parquet")


def _part(cfg, negs, sub):
    """Expert episode 0 (20 frames) and deviation episode 1 (20 frames), each its own rollout; substeps (40, 2, 7)."""
    n = 40
    c = {"index": np.arange(n), "label.active_leaf": np.zeros(n, np.int64), "mask.active_leaf": np.ones(n, np.float32),
         "label.phase": np.zeros(n, np.int64), "mask.phase": np.ones(n, np.float32),
         "label.fixture_state": np.zeros((n, 4), np.int64), "mask.fixture_state": np.zeros((n, 4), np.float32),
         "mask.action": np.r_[np.ones(20), np.zeros(20)].astype(np.float32), "action.substeps": sub,
         "label.predicate": np.zeros((n, cfg.max_leaves), np.float32),
         "mask.predicate": np.ones((n, cfg.max_leaves), np.float32)}
    spec = {"goal_leaves": [{"predicate": "on"}]}
    records = {e: {"pool": p, "taskspec": spec, "language": "put the bowl on the plate", "episode": {"index": e},
                   "window": {"frame_start": 0}} for e, p in enumerate(("expert", "deviation"))}
    ep_rows = {0: (0, 20), 1: (20, 40)}
    return SimpleNamespace(sf=2, stride=2, cols=c, records=records, episodes=[0, 1], negatives=negs), ep_rows


def _chunk(sub, row, cfg):
    return sub[row:row + cfg.chunk_len // 2].reshape(cfg.chunk_len, -1)


@pytest.fixture
def setup(tmp_path):
    cfg = _cfg()
    sub = np.random.default_rng(0).normal(size=(40, 2, 7)).astype(np.float32)
    expert = np.random.default_rng(1).normal(size=(cfg.chunk_len, 7)).astype(np.float32)
    shuffled = np.random.default_rng(2).normal(size=(cfg.chunk_len, 7)).astype(np.float32)
    # near_miss at deviation frame 4 (dataset row 24): its negative is the window's chunk, its positive the expert's
    rows = [_row(cfg, "near_miss", 1, 4, _chunk(sub, 24, cfg), expert, 3),
            _row(cfg, "segment_shuffle", 0, 4, shuffled, _chunk(sub, 4, cfg), 4),
            _row(cfg, "segment_shuffle", 1, 6, shuffled, _chunk(sub, 26, cfg), 5)]  # at a deviation anchor: unused
    _write(tmp_path, rows)
    negs = read_negatives(tmp_path, cfg, [0, 1])
    return SimpleNamespace(cfg=cfg, sub=sub, expert=expert, shuffled=shuffled, rows=rows, negs=negs, root=tmp_path)


def test_a_near_miss_slot_holds_the_experts_chunk_and_its_outcomes(setup):
    s = setup
    (nm,) = s.negs[(1, 4)]
    np.testing.assert_array_equal(nm["actions"], s.expert)  # the slot: the row's positive_actions
    np.testing.assert_array_equal(nm["negative_actions"], _chunk(s.sub, 24, s.cfg))  # the policy's: the window's
    np.testing.assert_array_equal(nm["outcome"]["contact"][0], np.ones(s.cfg.num_segments))  # pos_contact
    (sh,) = s.negs[(0, 4)]
    np.testing.assert_array_equal(sh["actions"], s.shuffled)  # other types as before: the row's actions, neg_*
    np.testing.assert_array_equal(sh["outcome"]["contact"][0], np.zeros(s.cfg.num_segments))
    assert "negative_actions" not in sh

    part, ep_rows = _part(s.cfg, s.negs, s.sub)
    a = anchors(s.root, s.cfg, part, ep_rows)
    key = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(a["episode"], a["frame"]))}
    i = key[(1, 4)]
    assert not a["positive"][i] and a["has_negative"][i]  # no FM positive, but a ranking pair
    assert a["positive"][key[(0, 4)]] and a["has_negative"][key[(0, 4)]]
    assert not a["has_negative"][key[(1, 6)]]  # a constructed type at a deviation anchor stays unused
    assert {k for k, i in key.items() if a["has_negative"][i]} == {(0, 4), (1, 4)}

    acts, lab = negative_slots(s.negs, 1, 4, False, part.cols, 24, s.cfg)
    np.testing.assert_array_equal(acts[0].numpy(), s.expert)
    assert lab["negative_type"][0] == NM and lab["mask.negative"][0] == 1 and lab["mask.negative"][1:].sum() == 0
    np.testing.assert_array_equal(lab["negative.contact"][0].numpy(), np.ones(s.cfg.num_segments))
    np.testing.assert_array_equal(lab["negative.predicate"][0].numpy(),
                                  np.asarray(s.rows[0]["pos_predicate"]).reshape(s.cfg.num_segments, -1))
    # at the expert's anchor the constructed negative, with its own (neg_*) outcome
    acts, lab = negative_slots(s.negs, 0, 4, True, part.cols, 4, s.cfg)
    np.testing.assert_array_equal(acts[0].numpy(), s.shuffled)
    assert lab["negative_type"][0] == SHUF and lab["negative.contact"][0].sum() == 0


def test_a_near_miss_whose_negative_is_not_the_windows_chunk_is_refused(setup):
    s = setup
    s.rows[0]["actions"] = (np.asarray(s.rows[0]["actions"]) + 0.1).tolist()
    _write(s.root, s.rows)
    part, ep_rows = _part(s.cfg, read_negatives(s.root, s.cfg, [0, 1]), s.sub)
    with pytest.raises(WindowError, match="near_miss row at episode 1 frame 4 has a negative that is not"):
        anchors(s.root, s.cfg, part, ep_rows)


def test_a_near_miss_at_a_positive_anchor_is_not_used(setup, caplog):
    s = setup
    s.rows[0]["episode_index"] = 0  # the expert's chunk at frame 4 would be its "negative": never reversed there
    s.rows[0]["actions"] = _chunk(s.sub, 4, s.cfg).reshape(-1).tolist()
    _write(s.root, s.rows[:1])
    part, ep_rows = _part(s.cfg, read_negatives(s.root, s.cfg, [0, 1]), s.sub)
    a = anchors(s.root, s.cfg, part, ep_rows)
    assert not a["has_negative"].any()
    assert "1 reversed (near_miss) pair(s) at (episode, frame) [(0, 4)]" in caplog.text


def _scores():
    """Two windows, two slots: window 0 a segment_shuffle slot, window 1 a near_miss slot (+ an empty slot each)."""
    score_pos = torch.tensor([0.2, 0.9])  # window 1's chunk (the policy's) scores high
    score_neg = torch.tensor([[0.6, 0.0], [0.1, 0.0]])  # window 1's slot (the expert's) scores low
    labels = {"negative_type": torch.tensor([[SHUF, -1], [NM, -1]]),
              "mask.negative": torch.tensor([[1.0, 0], [1.0, 0]])}
    return score_pos, score_neg, labels


def test_the_ranking_loss_reads_a_near_miss_pair_with_the_expert_as_positive():
    score_pos, score_neg, labels = _scores()
    out = {"score_pos": score_pos, "score_neg": score_neg}
    o2, l2 = ranking_view(out, labels)
    got = ranking_loss(o2["score_pos"], o2["score_neg"], 0.5, l2["mask.negative"])
    # shuffle: max(0, .5 - .2 + .6) = .9; near_miss: max(0, .5 - S(expert) .1 + S(policy) .9) = 1.3
    assert float(got) == pytest.approx((0.9 + 1.3) / 2)
    as_before = ranking_loss(score_pos, score_neg, 0.5, labels["mask.negative"])  # the policy chunk as positive
    assert float(as_before) == pytest.approx((0.9 + max(0.0, 0.5 - 0.9 + 0.1)) / 2)
    assert float(got) != pytest.approx(float(as_before))
    # a batch without a near_miss slot: the very objects it came with (the loss exactly as before)
    labels0 = {**labels, "negative_type": torch.tensor([[SHUF, -1], [SHUF, -1]])}
    o3, l3 = ranking_view(out, labels0)
    assert o3 is out and l3 is labels0


def test_validation_rank_acc_and_the_kinematic_scorer_count_near_miss_with_the_right_positive():
    score_pos, score_neg, labels = _scores()
    pos, neg = ranking_pairs(score_pos, score_neg, labels["negative_type"])
    # window 1's near_miss slot reversed (expert .1 vs policy .9); its empty slot (type -1) as it was
    np.testing.assert_allclose(pos.numpy(), [[0.2, 0.2], [0.1, 0.9]])
    np.testing.assert_allclose(neg.numpy(), [[0.6, 0.0], [0.9, 0.0]])

    acc = MetricAccumulator()
    heads = {"establish": torch.zeros(2, 5, 1), "preserve": torch.zeros(2, 5, 1), "phase": torch.zeros(2, 5, 6)}
    acc.add({"score_pos": score_pos, "score_neg": score_neg, "heads": heads}, labels, None, None,
            kinematic=torch.tensor([[1.0, 0.5], [0.0, 0.5]]))
    r = acc.result()
    assert r["n_pairs_by_type"] == {"segment_shuffle": 1, "near_miss": 1}
    assert r["rank_acc_by_type"] == {"segment_shuffle": 0.0, "near_miss": 0.0}  # expert .1 < policy .9
    assert r["shuffle_gap_by_type"]["near_miss"] == pytest.approx(0.1 - 0.9)
    assert r["kinematic_rank_acc_by_type"] == {"segment_shuffle": 1.0, "near_miss": 0.0}

    # the kinematic scorer: the policy's chunk is the window's, the expert's (smoother here) is the slot
    H = 16
    jumpy = torch.tensor([0.5, -0.5]).repeat(H // 2)[:, None].expand(H, 7).clone()
    smooth = torch.zeros(H, 7)
    slots = torch.stack([torch.stack([jumpy, smooth]), torch.stack([smooth, smooth])])
    inputs = SimpleNamespace(actions=torch.stack([smooth, jumpy]), negative_actions=slots,
                             past_actions=torch.zeros(2, 1, 4, 7))
    kin = kinematic_preferences(inputs, labels)
    # window 0 (shuffle): the window's smooth chunk preferred over the jumpy slot -> 1; window 1 (near_miss):
    # the expert's smooth slot preferred over the policy's jumpy window chunk -> 1 (as before this read 0)
    assert kin[0, 0] == 1.0 and kin[1, 0] == 1.0
