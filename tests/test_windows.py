"""Training windows (srwm.datasets.windows) over the real smoke build, and the window sampler.

Pure logic (sampler, schedule, segment aggregation, splits) runs without the simulator;
the `sim` tests read the session's smoke dataset back through LeRobotDataset.
"""

import json

import numpy as np
import pytest
import torch

from srwm.datasets.sampler import PoolSchedule, WindowSampler
from srwm.datasets.windows import (
    TrainingWindows, WindowConfig, WindowError, collate_windows, split_episodes,
)
from srwm.model.config import cpu_config, paper_config
from srwm.inputs import CAMERA_KEYS, prepare_images
from srwm.timebase import TimeBase


# ------------------------------------------------------------------------------------------ pure logic
def _table(n=300, seed=0):
    rng = np.random.default_rng(seed)
    pool = np.array(["expert"] * (n // 2) + ["deviation"] * (n // 4) + ["repair"] * (n - n // 2 - n // 4))
    stratum = np.where(rng.random(n) < 0.05, 1, 0) + 2 * (pool == "repair")  # a rare stratum 1 in expert
    rows = np.arange(n)
    return dict(pool=pool, stratum=stratum, segments=rows[:, None] + 2 * np.arange(4)[None],
                has_negative=rng.random(n) < 0.1)


def test_sampler_resume_gives_the_identical_order():
    t = _table()
    a = WindowSampler(t, batch_size=4, seed=3)
    full = [list(a) for _ in range(2)]  # two epochs
    b = WindowSampler(t, batch_size=4, seed=3)
    it = iter(b)
    head = [next(it) for _ in range(37)]
    state = json.loads(json.dumps(b.state_dict()))  # what a checkpoint stores
    c = WindowSampler(t, batch_size=4, seed=3)
    c.load_state_dict(state)
    assert head + list(c) == full[0]
    assert list(c) == full[1]
    assert list(WindowSampler(t, batch_size=4, seed=4)) != full[0]
    d = WindowSampler(t, batch_size=4, seed=3, segment_cap=2)
    with pytest.raises(ValueError, match="segment_cap"):
        d.load_state_dict(state)


def test_sampler_caps_segments_mixes_pools_and_stratifies():
    t = _table(1200)
    sched = PoolSchedule(start={"expert": 1.0}, end={"expert": 0.5, "repair": 0.5}, ramp_steps=40)
    s = WindowSampler(t, batch_size=4, seed=0, schedule=sched, segment_cap=3, negative_fraction=0.0, epoch_len=2000)
    order = np.array(list(s))
    assert 400 < len(order) < 2000  # the cap ends the epoch early
    counts = np.bincount(t["segments"][order].ravel())
    assert counts.max() <= 3  # the per-epoch duplicate cap
    pools = t["pool"][order]
    assert (pools[:4] == "expert").all()  # step 0: the schedule's start is expert only
    assert (pools[:40] == "repair").mean() < 0.2  # steps 0..9: repair weight <= 0.11
    assert not (pools == "deviation").any()  # the schedule never gives the deviation pool weight
    late = pools[160:400]
    assert 0.3 < (late == "repair").mean() < 0.7
    exp = order[pools == "expert"]
    rare = (t["stratum"][exp] == 1).mean()
    assert rare > 3 * (t["stratum"][t["pool"] == "expert"] == 1).mean()  # strata drawn uniformly
    assert sched(0) == {"expert": 1.0, "deviation": 0.0, "repair": 0.0} and sched(80)["repair"] == 0.5


def test_segment_events_are_kept_at_any_frame_of_the_segment():
    from srwm.datasets.windows import aggregate_segments

    ones = np.ones((3, 2, 4), np.float32)  # J = 3 segments of 2 frames, 4 leaves
    est = np.zeros_like(ones)
    est[1, 0, 1] = 1  # an establishment on the first frame of segment 1 (an odd frame)
    lab, mask = aggregate_segments(est, ones, "any")
    assert lab[1, 1] == 1 and lab[0].sum() == 0 and lab[2].sum() == 0 and mask.all()
    undefined = ones.copy()
    undefined[2, 1] = 0  # one frame of segment 2 undefined: no event seen -> undefined, not 0
    lab, mask = aggregate_segments(est, undefined, "any")
    assert (mask[2] == 0).all() and (mask[:2] == 1).all()
    valid = np.ones((3, 2), np.float32)
    valid[0, 1] = 0  # an illegal transition inside segment 0
    lab, mask = aggregate_segments(valid, np.ones_like(valid), "all")
    np.testing.assert_array_equal(lab, [0, 1, 1])
    hold = np.ones_like(ones)
    hold[2, 0, 3] = 0  # leaf 3 lost for one frame of segment 2, back by its boundary
    m = ones.copy()
    m[0, :, 0] = 0  # leaf 0 not established yet in segment 0
    lab, mask = aggregate_segments(hold, m, "hold")
    assert lab[2, 3] == 0 and lab[1, 3] == 1 and mask[0, 0] == 0 and lab[0, 0] == 0


def test_splits_are_read_from_info_and_must_not_overlap(tmp_path):
    info = {"total_episodes": 10, "splits": {"train": "0:7", "val": "7:10"}}
    assert split_episodes(tmp_path, info, "val") == [7, 8, 9]
    assert split_episodes(tmp_path, {"total_episodes": 3, "splits": {"train": "0:2,2:3"}}, "train") == [0, 1, 2]
    with pytest.raises(WindowError, match="both splits"):
        split_episodes(tmp_path, {"total_episodes": 5, "splits": {"train": "0:4", "val": "3:5"}}, "val")


# ------------------------------------------------------------------------------------------ smoke dataset
@pytest.fixture(scope="module")
def cpu_windows(smoke_dataset, tmp_path_factory):
    cfg = WindowConfig.from_model_config(cpu_config(), cache_dir=str(tmp_path_factory.mktemp("frames")), progress=False)
    return TrainingWindows(smoke_dataset, cfg)


def _lerobot(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("srwm/smoke", root=root)


@pytest.mark.sim
def test_cpu_batch_trains_the_real_model(cpu_windows):
    from srwm.model.factory import build_model
    from srwm.model.losses import srwm_objective

    torch.manual_seed(0)
    mc = cpu_config()
    sampler = WindowSampler(cpu_windows.anchor_table(), batch_size=4, seed=0)
    loader = torch.utils.data.DataLoader(cpu_windows, batch_size=4, sampler=sampler, collate_fn=collate_windows)
    batch = next(iter(loader))
    x, s, b = batch.inputs, mc.backbone.image_size, 4
    assert x.images.shape == (b, mc.history, 2, 3, s, s) and x.images.dtype == torch.uint8
    assert x.future_images.shape == (b, mc.num_segments, 2, 3, s, s)
    assert x.actions.shape == (b, mc.chunk_len, 7) and x.past_actions.shape == (b, mc.history - 1, mc.segment_len, 7)
    assert x.state.shape == (b, mc.history, 8) and x.future_state.shape == (b, mc.num_segments, 8)
    assert x.instruction_ids.shape == (b, mc.instruction.max_tokens) and int(x.instruction_ids.max()) < mc.instruction.vocab_size
    assert x.negative_actions.shape == (b, 4, mc.chunk_len, 7) and batch.labels["mask.negative"].shape == (b, 4)
    assert batch.labels["target_patch"].shape == (b, 2 * mc.patches_per_view)
    assert batch.labels["establish"].shape == (b, mc.num_segments, mc.max_leaves)
    assert set(batch.meta) >= {"pool", "dataset", "episode_index", "frame_index", "task"} and batch.meta["pool"] == ["expert"] * b
    model = build_model(mc, "srwm")
    model.set_norm_stats(cpu_windows.norm_stats)
    out = model(batch.inputs)
    loss, terms = srwm_objective(out, batch.labels, role_names=model.role_names)
    assert torch.isfinite(loss) and float(terms["role"].detach()) > 0 and float(terms["contact"].detach()) > 0
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


@pytest.mark.sim
def test_paper_config_shapes(smoke_dataset, tmp_path):
    mc = paper_config()
    w = TrainingWindows(smoke_dataset, WindowConfig.from_model_config(mc, cache_dir=str(tmp_path), progress=False))
    batch = collate_windows([w[0], w[len(w) - 1]])
    x = batch.inputs
    assert x.images.shape == (2, mc.history, 2, 3, 224, 224) and x.past_actions.shape == (2, 2, 4, 7)
    assert x.future_images.shape == (2, 4, 2, 3, 224, 224) and x.instruction_ids.shape == (2, 24)
    assert batch.labels["goal_patch"].shape == (2, 2 * 16 * 16)
    n = len(w.parts[0].cols["index"])  # one episode, from its rollout's frame 0
    # no window runs past the episode end; the first frames' history repeats frame 0, as in closed loop
    assert len(w) == n - mc.num_segments * 2
    first = w[0]["inputs"]
    assert torch.equal(first["images"][0], first["images"][-1]) and torch.equal(first["state"][0], first["state"][-1])
    noop = torch.tensor([0, 0, 0, 0, 0, 0, -1], dtype=first["past_actions"].dtype)
    assert torch.equal(first["past_actions"], noop.expand_as(first["past_actions"]))


@pytest.mark.sim
def test_windows_align_with_the_stored_frames(cpu_windows, smoke_dataset):
    import pyarrow.parquet as pq

    ds = _lerobot(smoke_dataset)
    negs = pq.read_table(smoke_dataset / "negatives.parquet").to_pylist()
    by_frame = {}
    for r in negs:
        by_frame.setdefault(r["anchor_frame"], []).append(r)
    frames = cpu_windows.parts[0].anchors["frame"]
    picks = sorted({0, len(cpu_windows) - 1} | {int(np.flatnonzero(frames == f)[0]) for f in by_frame if f in frames})
    assert len(picks) >= 3 and any(int(frames[i]) in by_frame for i in picks)
    for i in picks:
        it = cpu_windows[i]
        t = it["meta"]["frame_index"]
        fut = [t + 2 * j for j in range(1, 5)]
        rows = [ds[f] for f in fut]
        np.testing.assert_array_equal(it["inputs"]["future_state"].numpy(), np.stack([r["observation.state"].numpy() for r in rows]))
        for v, key in enumerate(CAMERA_KEYS):
            raw = np.stack([(r[key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for r in rows])
            np.testing.assert_array_equal(it["inputs"]["future_images"][:, v].numpy(), prepare_images(raw, 64).numpy())
        chunk = np.concatenate([ds[f]["action.substeps"].numpy() for f in range(t, t + 8)])
        np.testing.assert_array_equal(it["inputs"]["actions"].numpy(), chunk)  # 16 control steps, not 8 frame actions
        assert not np.allclose(chunk[0::2], chunk[1::2])
        for k in ("contact", "grasp", "conjunction", "phase"):
            np.testing.assert_array_equal(it["labels"][k].numpy(), np.array([float(r[f"label.{k}"]) for r in rows]))
        if t in by_frame:  # the builder's own record of the positive chunk at this anchor
            for slot, r in enumerate(by_frame[t][:4]):
                np.testing.assert_allclose(it["inputs"]["actions"].numpy().ravel(), r["positive_actions"], atol=1e-6)
                np.testing.assert_allclose(it["inputs"]["negative_actions"][slot].numpy().ravel(), r["actions"], atol=1e-6)
                j = [int(k) for k in np.flatnonzero(np.asarray(r["pos_phase_mask"]) > 0)]
                np.testing.assert_array_equal(it["labels"]["phase"].numpy()[j], np.asarray(r["pos_phase"])[j])
                assert it["labels"]["negative_executed"][slot] == 1
                assert it["labels"]["mask.negative"][slot] == float(not r["same_outcome"])
                np.testing.assert_array_equal(it["labels"]["negative.contact"][slot].numpy(), r["neg_contact"])
            assert it["labels"]["mask.negative"][len(by_frame[t]):].sum() == 0  # padded slots
    it2 = cpu_windows[picks[0]]
    assert torch.equal(it2["inputs"]["images"], cpu_windows[picks[0]]["inputs"]["images"])  # deterministic


@pytest.mark.sim
def test_time_base_mismatch_is_refused(smoke_dataset):
    for kw, want in (({"time_base": TimeBase(8, 2)}, "H=8, J=2"), ({"time_base": TimeBase(16, 2)}, "H=16, J=2")):
        cfg = WindowConfig.from_model_config(cpu_config(), **kw)
        with pytest.raises(WindowError) as e:
            TrainingWindows(smoke_dataset, cfg)
        assert "H=16, J=4" in str(e.value) and want in str(e.value) and str(smoke_dataset) in str(e.value)
    with pytest.raises(WindowError, match="no 'val' episodes|no dataset has 'val'"):
        TrainingWindows(smoke_dataset, WindowConfig.from_model_config(cpu_config()), split="val")


@pytest.mark.sim
def test_norm_stats_are_the_datasets_own_without_padding(cpu_windows, smoke_dataset):
    import pyarrow.parquet as pq

    t = pq.read_table(next((smoke_dataset / "data").rglob("*.parquet"))).to_pydict()
    sub = np.asarray(t["action.substeps"], np.float64).reshape(-1, 7)  # every 20 Hz control action
    state = np.asarray(t["observation.state"], np.float64)
    st = cpu_windows.norm_stats
    assert set(st) == {"action", "observation.state"} and all(set(v) == {"mean", "std", "min", "max"} for v in st.values())
    assert len(st["action"]["mean"]) == 7 and len(st["observation.state"]["std"]) == 8
    np.testing.assert_allclose(st["action"]["mean"], sub.mean(0), atol=1e-5)
    np.testing.assert_allclose(st["action"]["std"], sub.std(0), atol=1e-4)
    np.testing.assert_allclose(st["observation.state"]["max"], state.max(0), atol=1e-6)
    json.dumps(st)  # travels with the checkpoint as JSON


def _fake_part(with_mask_action: bool, lens=(20, 20, 30), one_rollout=False, frame_starts=(5, 5, 5)):
    """Three episodes: expert, deviation, repair (positives from frame 10); by default each its own rollout."""
    from types import SimpleNamespace

    pools = ("expert", "deviation", "repair")
    n = sum(lens)
    starts = np.cumsum((0,) + lens[:-1])
    c = {"index": np.arange(n), "label.active_leaf": np.zeros(n, np.int64), "mask.active_leaf": np.ones(n, np.float32),
         "label.phase": np.zeros(n, np.int64), "mask.phase": np.ones(n, np.float32),
         "label.fixture_state": np.zeros((n, 4), np.int64), "mask.fixture_state": np.zeros((n, 4), np.float32)}
    c["mask.fixture_state"][:, 0] = 1
    c["label.fixture_state"][starts[0] + 12:starts[0] + 20, 0] = 1  # a drawer opens at expert frame 12
    valid = np.ones(n, np.float32)
    valid[starts[1]:starts[2]] = 0
    valid[starts[2]:starts[2] + 10] = 0
    if with_mask_action:
        c["mask.action"] = valid
    spec = {"goal_leaves": [{"predicate": "open"}]}
    records = {e: {"pool": p, "taskspec": spec, "language": "open the drawer", "episode": {"index": 0 if one_rollout else e},
                   "window": {"frame_start": fs, "suffix_start": fs * 2 + 19}}
               for e, (p, fs) in enumerate(zip(pools, frame_starts))}
    negs = {(0, 4): [{"rank": True}], (2, 4): [{"rank": True}], (2, 12): [{"rank": False}], (2, 14): [{"rank": True}]}
    ep_rows = {e: (int(s), int(s) + l) for e, (s, l) in enumerate(zip(starts, lens))}
    return SimpleNamespace(sf=2, stride=2, cols=c, records=records, episodes=[0, 1, 2], negatives=negs), ep_rows


@pytest.mark.parametrize("with_mask_action", [True, False])
def test_anchors_keep_deviations_out_of_positives(with_mask_action, tmp_path):
    from srwm.datasets.windows import anchors

    cfg = WindowConfig.from_model_config(cpu_config())  # T = 2, J = 4, 2 frames a segment
    part, ep_rows = _fake_part(with_mask_action)
    a = anchors(tmp_path, cfg, part, ep_rows)
    for e, (s, b) in ep_rows.items():
        fr = a["frame"][a["episode"] == e]
        np.testing.assert_array_equal(fr, np.arange(2, b - s - 8))  # full history and J future frames inside
    assert not a["positive"][a["pool"] == "deviation"].any()
    rep = a["pool"] == "repair"
    np.testing.assert_array_equal(a["positive"][rep], a["frame"][rep] >= 10)  # from the suffix on
    assert a["positive"][a["pool"] == "expert"].all()
    has = {(int(e), int(f)) for e, f in zip(a["episode"][a["has_negative"]], a["frame"][a["has_negative"]])}
    assert has == {(0, 4), (2, 14)}  # a ranking negative only where the positive is one
    ev = [s.endswith("True") for s in a["stratum"][a["episode"] == 0]]
    fr0 = a["frame"][a["episode"] == 0]
    np.testing.assert_array_equal(ev, (fr0 < 12) & (fr0 + 8 >= 12))  # windows whose boundaries see the opening


@pytest.mark.sim
def test_several_datasets_are_one_window_set(cpu_windows, smoke_dataset):
    two = TrainingWindows([smoke_dataset, smoke_dataset], cpu_windows.cfg, vocabulary=cpu_windows.vocabulary)
    assert len(two) == 2 * len(cpu_windows)
    tab, one = two.anchor_table(), cpu_windows.anchor_table()
    n = len(cpu_windows)
    np.testing.assert_array_equal(tab["segments"][n:], tab["segments"][:n])  # a repeated demo: the same segments
    assert len(np.unique(one["segments"])) > n // 2  # distinct motion: distinct segments
    np.testing.assert_allclose(two.norm_stats["action"]["std"], cpu_windows.norm_stats["action"]["std"], rtol=1e-6)
    last = two[len(two) - 1]
    assert torch.equal(last["inputs"]["actions"], cpu_windows[len(cpu_windows) - 1]["inputs"]["actions"])


def test_a_short_deviation_window_borrows_its_rollouts_frames(tmp_path):
    """Expert [0, 20), deviation [20, 26), repair [15, 50) source frames of ONE rollout (as the builder writes them)."""
    from srwm.datasets.windows import anchors

    cfg = WindowConfig.from_model_config(cpu_config())
    part, ep_rows = _fake_part(True, lens=(20, 6, 35), one_rollout=True, frame_starts=(0, 20, 15))
    a = anchors(tmp_path, cfg, part, ep_rows)
    dev = a["pool"] == "deviation"
    np.testing.assert_array_equal(a["source_frame"][dev], np.arange(20, 26))  # none without the neighbours
    assert not a["positive"][dev].any()
    s0 = ep_rows[2][0]  # repair rows hold source frames 15..49
    np.testing.assert_array_equal(a["span"][dev][0], list(range(18, 26)) + [s0 + k for k in range(11, 14)])
    exp = a["pool"] == "expert"
    np.testing.assert_array_equal(a["source_frame"][exp], np.arange(0, 20))  # futures run on into the rollout
    # the rollout's first two frames: history before frame 0 is frame 0 (pre_start frames of no-ops)
    np.testing.assert_array_equal(a["pre_start"][exp][:3], [2, 1, 0])
    np.testing.assert_array_equal(a["span"][exp][0][:4], [0, 0, 0, 1])
    np.testing.assert_array_equal(a["span"][exp][1][:4], [0, 0, 1, 2])
    assert (a["pre_start"][~exp] == 0).all()  # windows inside the rollout never pad
    np.testing.assert_array_equal(a["positive"][exp], a["source_frame"][exp] + 8 <= 20)  # no deviation step in a positive


def test_first_demos_keeps_n_expert_episodes_per_task_and_every_other_pool():
    from srwm.datasets.windows import first_demos

    recs = {e: {"pool": "expert", "task_index": e % 2, "placement_seed": 10 - e} for e in range(8)}
    recs[8] = {"pool": "deviation", "task_index": 0, "placement_seed": 200}
    recs[9] = {"pool": "repair", "task_index": 1, "placement_seed": 200}
    # task 0: episodes 0, 2, 4, 6 with seeds 10, 8, 6, 4 -> the two lowest seeds are episodes 6 and 4
    assert first_demos(list(range(10)), recs, 2) == [4, 5, 6, 7, 8, 9]
    assert first_demos(list(range(10)), recs, 9) == list(range(10))
