"""`source = "policy_rollout"` (issue 22 item 1): the committed libero_object checkpoint drives libero_object task 0
from a sampled training placement, hands over to the scripted expert after a few steps, and the build writes a
deviation episode (the policy's steps) and a repair episode whose `suffix_start` is the hand-over; the build
summary and `srwm-label inspect` count the hand-over and the expert's recovery."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "libero_object50_srwm_cpu"
HANDOVER = 24

TINY = f'''
name = "policy_tiny"
source = "policy_rollout"
fps = 10
image_size = 64

[[tasks]]
suite = "libero_object"
indices = [0]

[splits]
placement = "sampled"
train = [0]

[episodes]
max_steps = 400
max_retries = 0

[negatives]
types = []

[policy_rollout]
checkpoint = "{CHECKPOINT}"
handover_step = {HANDOVER}
handover_on = ["dropped", "stalled"]
noise_scale = 0.5
noise_seed = 21
'''


@pytest.mark.sim
def test_policy_rollout_build_writes_deviation_and_repair_at_the_handover(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from srwm.datasets.inspect import summary
    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import build_dataset
    from srwm.eval.handover import policy_driver

    p = tmp_path / "policy_tiny.toml"
    p.write_text(TINY)
    m = load_manifest(p)
    out = tmp_path / "ds"
    build_dataset(m, out, policy=policy_driver(m), log=lambda *a: None)

    eps = [json.loads(line) for line in (out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    assert {e["pool"] for e in eps} == {"deviation", "repair"}, [e["pool"] for e in eps]
    dev = next(e for e in eps if e["pool"] == "deviation")
    rep = next(e for e in eps if e["pool"] == "repair")
    h = rep["source_info"]["handover"]
    assert h["step"] <= HANDOVER and rep["window"]["suffix_start"] == h["step"]
    assert h["reason"] in ("step", "dropped", "stalled", "policy_success")
    assert dev["window"]["step_start"] == 0 and dev["window"]["step_end"] == h["step"]
    assert rep["success"] and h["recovered"] != h["policy_success"]
    pol = rep["source_info"]["policy"]
    assert pol["checkpoint_sha256"] and pol["rule"] == "candidate0" and pol["steps"] == h["step"]

    ds = LeRobotDataset(json.loads((out / "meta" / "srwm.json").read_text())["repo_id"], root=out)
    assert ds.num_episodes == 2
    # the repair episode's actions are positives from the hand-over on, its policy context is not
    ep_idx = np.asarray(ds.hf_dataset["episode_index"])
    mask = np.asarray(ds.hf_dataset["mask.action"], np.float32).reshape(-1)[ep_idx == rep["dataset_episode"]]
    first = rep["positive_frame_start"]
    assert first > 0 and mask[:first].sum() == 0 and mask[first:].all()
    assert np.asarray(ds.hf_dataset["mask.action"], np.float32).reshape(-1)[ep_idx == dev["dataset_episode"]].sum() == 0

    build = json.loads((out / "meta" / "srwm.json").read_text())["build"]
    (t,) = build["handovers_by_task"]
    assert (t["suite"], t["task_id"], t["attempts"], t["handovers"], t["failed"], t["kept"]) == \
        ("libero_object", 0, 1, 1, 0, 1)
    assert t["recovered"] + t["policy_solved"] == 1
    text = summary(out)
    assert "handover  libero_object task 0: 1 policy rollouts, 1 handed over" in text, text
