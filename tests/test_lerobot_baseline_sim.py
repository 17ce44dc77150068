"""LeRobot's own policies as srwm-eval generators (issue 25 item 4): a Diffusion Policy and an ACT that
`lerobot-train` trained on the smoke build run as Candidate 0 through srwm-eval's whole path, their first
batch is the one LeRobot's dataset gives on the episode's frame 0, and rules that need a world model are
refused. Sampled placements only (the smoke episode's, a validation seed): no official init is touched."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from srwm.eval.rules import Rule

pytestmark = pytest.mark.sim
torch.set_num_threads(1)

RUN = """
name = "lerobot_{policy}_check"
suite = "libero_spatial"
tasks = [0]
placement = "sampled"
placement_seeds = [3]
placement_split = "val"
seeds = [0]

[[checkpoints]]
name = "{policy}"
path = "{path}"

[decision]
K = 1
rules = {rules}

[protocol]
step_limit = 24
"""


def _trained(lerobot_trained, policy):
    out, r = lerobot_trained(policy)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    return out


@pytest.mark.parametrize("policy", ["diffusion", "act"])
def test_srwm_eval_runs_a_lerobot_checkpoint_as_candidate0(lerobot_trained, policy, tmp_path):
    from srwm.confio import sha256_file
    from srwm.records import outcomes as R

    out = _trained(lerobot_trained, policy)
    cfg = tmp_path / "run.toml"
    cfg.write_text(RUN.format(policy=policy, path=out, rules='["candidate0"]'))
    r = subprocess.run([str(Path(sys.executable).parent / "srwm-eval"), "run", str(cfg), "--out", str(tmp_path / "ev")],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert f"lerobot_{policy}" in r.stdout and "candidate0" in r.stdout
    (row,) = R.read_rollouts(sorted((tmp_path / "ev" / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}")))
    weights = out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    assert (row.variant, row.rule, row.K, row.split, row.init_kind) == (f"lerobot_{policy}", "candidate0", 1, "val",
                                                                         "sampled")
    assert row.checkpoint_sha256 == sha256_file(weights)
    # the policy's own cadence: n_action_steps = 8 actions at the build's 10 fps = 16 control steps a replan
    assert row.steps == 24 and row.replans == 2 and row.generation_calls == 2
    (log,) = (tmp_path / "ev" / "logs").glob("*.npz")
    with np.load(log) as z:
        acts, reps = z["actions"], json.loads(str(z["replans"]))
    assert [x["executed"] for x in reps] == [16, 8]
    # each 10 fps action is held for the two 20 Hz control steps of its frame
    np.testing.assert_array_equal(acts[0::2], acts[1::2])
    assert np.abs(acts[0] - acts[2]).max() > 0  # and the held actions are the policy's, not one constant


def test_rules_that_need_a_world_model_are_refused(lerobot_trained, tmp_path):
    out = _trained(lerobot_trained, "diffusion")
    cfg = tmp_path / "run.toml"
    cfg.write_text(RUN.format(policy="diffusion", path=out, rules='["candidate0", "selector"]'))
    r = subprocess.run([str(Path(sys.executable).parent / "srwm-eval"), "run", str(cfg), "--out", str(tmp_path / "ev")],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 1, r.stdout + r.stderr  # srwm-eval: a bad run config
    assert str(cfg) in r.stderr and "only rule 'candidate0'" in r.stderr and "['selector']" in r.stderr
    assert not (tmp_path / "ev" / "rollouts").exists()


def test_the_policys_first_batch_is_lerobots_own_on_frame_0(lerobot_trained, smoke_dataset):
    """From the smoke episode's own placement, the evaluator's first batch (before and after the policy's
    preprocessor) is what `LeRobotDataset` gives the policy at frame 0 (n_obs_steps = 2: frame 0 twice), images
    within codec error, state exact; the chunk executed is the policy's on that batch under the recorded seed,
    and a rerun executes the same actions."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from srwm.eval.policy import load_generator
    from srwm.eval.rollout import RolloutSettings, TaskEnv, run_rollout

    out = _trained(lerobot_trained, "diffusion")
    gen = load_generator(str(out))
    model = gen.model
    assert gen.variant == "lerobot_diffusion" and model.n_obs == 2 and model.stride == 2 and gen.prefix_steps == 16
    rec = json.loads((smoke_dataset / "meta" / "srwm_episodes.jsonl").read_text().splitlines()[0])
    assert rec["pool"] == "expert" and rec["placement"] == "sampled" and rec["window"]["frame_start"] == 0
    te = TaskEnv.make("libero_spatial", 0, 64, ["agentview", "robot0_eye_in_hand"])
    try:
        runs = []
        for _ in range(2):
            seen = []
            st = RolloutSettings(K=1, prefix_steps=gen.prefix_steps, step_limit=16)
            res = run_rollout(te, gen, Rule("candidate0", 0), None, rec["placement_seed"], 0, st,
                              input_hook=seen.append, placement_seed=rec["placement_seed"])
            runs.append((seen[0], res))
    finally:
        te.close()
    (ev, res), (_, res2) = runs
    np.testing.assert_array_equal(res.actions, res2.actions)

    meta = LeRobotDatasetMetadata("srwm/smoke", root=smoke_dataset)
    ds = LeRobotDataset("srwm/smoke", root=smoke_dataset, delta_timestamps=resolve_delta_timestamps(
        model.policy.config, meta))
    item = ds[0]  # episode 0, frame 0
    assert int(item["episode_index"]) == rec["dataset_episode"] and int(item["frame_index"]) == 0
    keys = [k for _, k in model.image_keys]
    assert keys == ["observation.images.image", "observation.images.image2"]
    for v, k in model.image_keys:
        mine = ev.images[0, :, v].float() / 255.0  # (2, 3, 64, 64)
        theirs = item[k]
        assert mine.shape == theirs.shape
        err = (mine - theirs).abs() * 255.0
        assert err.mean() < 3.0 and torch.quantile(err.flatten(), 0.99) < 25, (k, err.mean(), err.max())
    torch.testing.assert_close(ev.state[0], item["observation.state"], atol=1e-6, rtol=0)
    batch_ev = model.encode(ev)
    batch_ds = model.pre({**{k: item[k][None] for k in keys}, "observation.state": item["observation.state"][None],
                          "task": [te.language]})
    torch.testing.assert_close(batch_ev["observation.state"], batch_ds["observation.state"], atol=1e-5, rtol=0)
    # the executed chunk is the policy's on this batch under the replan's recorded seed (through the bounds)
    seed = res.seeds_first[0]
    want = np.clip(model.chunk(batch_ev, seed), res.safety.low, res.safety.high)
    np.testing.assert_allclose(res.actions[:16], want, atol=1e-6)
    near = model.chunk(batch_ds, seed)  # the dataset's batch: images differ by codec error only
    assert np.abs(near - model.chunk(batch_ev, seed)).max() < 0.05
