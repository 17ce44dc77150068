"""near_miss negatives (issue 23 item 3) on a real scene: the committed libero_object checkpoint drives task 0 from
sampled training placement 0 (the policy_rollout test's manifest) with a short stall trigger, stalls at a missed
grasp and is handed over; the build's near_miss row is anchored at the start of the policy's last executed chunk
before the stall began, its negative is the policy's own executed actions from there, its positive the scripted
expert's chunk from the same stored state, both executed with stored outcomes, and `srwm-label inspect` counts
it with its outcome-differing fraction and the kinematic scorer's RankAcc. The cpu SR-WM then trains on that
build with the pair in its batches, the expert's chunk as the positive (one build for both tests)."""

import json
import os

import numpy as np
import pytest
from test_policy_rollout_sim import HANDOVER, TINY

os.environ.setdefault("MUJOCO_GL", "egl")

# placement 0 under this checkpoint and noise seed stalls at a missed grasp near step 77 (hand still, gripper
# closed on nothing): a 10-step stall trigger hands over there, long before the step hand-over
NEAR_MISS = TINY.replace(f"handover_step = {HANDOVER}", "handover_step = 120\nstall_steps = 10") \
    .replace('types = ["segment_shuffle"]', 'types = ["near_miss"]')


@pytest.fixture(scope="module")
def near_miss_build(tmp_path_factory):
    """The near_miss manifest built once for this module -> the dataset root."""
    from srwm.cli.label import main

    assert 'types = ["near_miss"]' in NEAR_MISS and "stall_steps = 10" in NEAR_MISS
    tmp = tmp_path_factory.mktemp("near_miss")
    p = tmp / "near_miss_tiny.toml"
    p.write_text(NEAR_MISS)
    out = tmp / "ds"
    assert main(["build", str(p), "--out", str(out)]) == 0
    return out


@pytest.mark.sim
@pytest.mark.timeout(1800)  # a few CPU minutes: the policy, the expert's continuation and the expert from the anchor
def test_near_miss_rows_are_the_policys_executed_chunk_beside_the_experts_from_the_anchor(near_miss_build, capsys):
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from srwm.cli.label import main

    out = near_miss_build
    capsys.readouterr()

    eps = [json.loads(line) for line in (out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    dev = next(e for e in eps if e["pool"] == "deviation")
    h, chunks = dev["source_info"]["handover"], dev["source_info"]["policy"]["chunks"]
    assert h["reason"] == "stalled" and 0 < h["onset"] < h["step"] < 120, h

    rows = [r for r in pq.read_table(out / "negatives.parquet").to_pylist() if r["type"] == "near_miss"]
    assert len(rows) == 1, [r["type"] for r in rows]
    (r,) = rows
    H, stride = r["chunk"], r["stride"]
    a = r["anchor_step"]
    # the anchor: the last model chunk start before the onset with H policy steps before the hand-over
    starts = [c["step"] for c in chunks if not c["origin"].startswith("fallback")]
    fit = [s for s in starts if s % stride == 0 and s < h["onset"] and s + H <= h["step"]]
    assert r["episode_index"] == dev["dataset_episode"] and a == max(fit) and r["anchor_frame"] == a // stride
    params = json.loads(r["params"])
    assert (params["reason"], params["onset"], params["handover_step"]) == ("stalled", h["onset"], h["step"])
    assert params["expert_steps"] > H  # the expert from the anchor went on to finish the task

    ds = LeRobotDataset(json.loads((out / "meta" / "srwm.json").read_text())["repo_id"], root=out)
    hf = ds.hf_dataset.with_format("numpy")
    ep_idx = np.asarray(hf["episode_index"])
    sub = np.stack(list(hf["action.substeps"]))[ep_idx == dev["dataset_episode"]].reshape(-1, 7)
    neg = np.asarray(r["actions"], np.float32).reshape(H, 7)
    pos = np.asarray(r["positive_actions"], np.float32).reshape(H, 7)
    np.testing.assert_array_equal(neg, sub[a:a + H])  # the policy's own executed actions from the anchor
    assert np.abs(pos - neg).max() > 1e-3  # the expert's chunk is another one

    # executed from the stored state, both chunks replayed, outcomes stored for both
    assert r["executed"] and not r.get("dropped") and r["replay_error"] <= 1e-3
    J = r["segments"]
    assert len(r["neg_grasp"]) == len(r["pos_grasp"]) == J and len(r["neg_goal_dist"]) == len(r["pos_goal_dist"])
    assert isinstance(r["same_outcome"], bool) and (r["same_outcome"] == (r["outcome_diff"] == ""))

    build = json.loads((out / "meta" / "srwm.json").read_text())["build"]
    assert build["negatives"]["executed"] == {"near_miss": 1}
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out.splitlines()
    line = next(x for x in text if x.strip().startswith("near_miss"))
    assert " 1   outcome differs " in line and "kinematic RankAcc" in line and "RankAcc -" not in line, line
    # the per-task census of why policy rollouts got none (here the one rollout got one)
    assert any(x.startswith("near_miss libero_object task 0: 1/1 policy rollouts with a near_miss row; without: -")
               for x in text), text


@pytest.mark.sim
@pytest.mark.timeout(1800)
def test_the_cpu_model_trains_the_near_miss_pair_with_the_experts_chunk_as_positive(near_miss_build, tmp_path,
                                                                                    monkeypatch):
    """Two steps of the cpu config, drawing deviation windows with a ranking pair only (the near_miss anchor):
    the batch holds the policy's chunk as the window's actions (no FM target) and the expert's chunk in the slot
    with its executed outcomes; the ranking loss sees (expert, policy); validation on the same windows reports
    near_miss as its own type, its kinematic figure the dataset's (`srwm-label inspect`'s) on that pair."""
    import pyarrow.parquet as pq

    from srwm.labeling.kinematic import prefers_positive
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from srwm.datasets.schema import NEGATIVE_TYPES
    from srwm.train import loop
    from srwm.train.config import TrainConfig

    ds = near_miss_build
    (r,) = [r for r in pq.read_table(ds / "negatives.parquet").to_pylist() if r["type"] == "near_miss"]
    H = r["chunk"]
    policy = np.asarray(r["actions"], np.float32).reshape(H, 7)
    expert = np.asarray(r["positive_actions"], np.float32).reshape(H, 7)
    seen = []
    real_view, real_inputs = loop.ranking_view, loop.batch_inputs

    def spy_inputs(batch, blind=False):
        seen.append({"batch": batch})
        return real_inputs(batch, blind)

    def spy_view(out, labels):
        got = real_view(out, labels)
        seen[-1].update(out=out, view=got[0])
        return got

    monkeypatch.setattr(loop, "batch_inputs", spy_inputs)
    monkeypatch.setattr(loop, "ranking_view", spy_view)
    cfg = TrainConfig(data=[str(ds)], max_steps=2, batch_size=2, device="cpu", precision="fp32", sigreg_projections=32,
                      warmup_steps=1, log_every=1, val_max_windows=4, val_split="train", epoch_len=4,
                      negative_fraction=1.0, pool_schedule={"start": {"deviation": 1.0}, "end": {"deviation": 1.0}})
    res = loop.train(cfg, tmp_path / "run", log=lambda *a: None)
    assert res.step == 2 and len(seen) == 2

    hits = 0
    for s in seen:
        b, out, view = s["batch"], s["out"], s["view"]
        nn = b.inputs.negative_actions.shape[1]
        for i, (e, f) in enumerate(zip(b.meta["episode_index"], b.meta["frame_index"])):
            if (e, f) != (r["episode_index"], r["anchor_frame"]):
                continue
            hits += 1
            np.testing.assert_array_equal(b.inputs.actions[i].numpy(), policy)  # the window: the policy's chunk
            np.testing.assert_array_equal(b.inputs.negative_actions[i, 0].numpy(), expert)  # the slot: the expert's
            assert int(b.labels["negative_type"][i, 0]) == NEGATIVE_TYPES.index("near_miss")
            assert float(b.labels["mask.negative"][i, 0]) == float(r["same_outcome"] is False) == 1.0
            np.testing.assert_array_equal(b.labels["negative.contact"][i, 0].numpy(), r["pos_contact"])
            assert float(b.labels["mask.action"][i].sum()) == 0 and float(out["fm_act_mask"][i].sum()) == 0
            # the ranking pair (slot 0 of window i): positive = the slot's (expert's) score, negative = the window's
            assert float(view["score_pos"][i * nn].detach()) == float(out["score_neg"][i, 0].detach())
            assert float(view["score_neg"][i * nn, 0].detach()) == float(out["score_pos"][i].detach())
    assert hits >= 2, [s["batch"].meta for s in seen]

    val = res.last_val
    assert val["n_pairs_by_type"] == {"near_miss": 1} and "near_miss" in val["rank_acc_by_type"]
    hf = LeRobotDataset(json.loads((ds / "meta" / "srwm.json").read_text())["repo_id"], root=ds) \
        .hf_dataset.with_format("numpy")
    sub = np.stack(list(hf["action.substeps"]))[np.asarray(hf["episode_index"]) == r["episode_index"]].reshape(-1, 7)
    a = r["anchor_step"]
    assert val["kinematic_rank_acc_by_type"]["near_miss"] == prefers_positive(expert, policy, sub[a - 1])
