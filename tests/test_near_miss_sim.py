"""near_miss negatives (issue 23 item 3) on a real scene: the committed libero_object checkpoint drives task 0 from
sampled training placement 0 (the policy_rollout test's manifest) with a short stall trigger, stalls at a missed
grasp and is handed over; the build's near_miss row is anchored at the start of the policy's last executed chunk
before the stall began, its negative is the policy's own executed actions from there, its positive the scripted
expert's chunk from the same stored state, both executed with stored outcomes, and `srwm-label inspect` counts
it with its outcome-differing fraction and the kinematic scorer's RankAcc."""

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


@pytest.mark.sim
@pytest.mark.timeout(1800)  # a few CPU minutes: the policy, the expert's continuation and the expert from the anchor
def test_near_miss_rows_are_the_policys_executed_chunk_beside_the_experts_from_the_anchor(tmp_path, capsys):
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from srwm.cli.label import main

    assert 'types = ["near_miss"]' in NEAR_MISS and "stall_steps = 10" in NEAR_MISS
    p = tmp_path / "near_miss_tiny.toml"
    p.write_text(NEAR_MISS)
    out = tmp_path / "ds"
    assert main(["build", str(p), "--out", str(out)]) == 0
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
    line = next(x for x in capsys.readouterr().out.splitlines() if x.strip().startswith("near_miss"))
    assert " 1   outcome differs " in line and "kinematic RankAcc" in line and "RankAcc -" not in line, line
