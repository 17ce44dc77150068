"""`source = "policy_rollout"` (issue 22 item 1): the committed libero_object checkpoint drives libero_object task 0
from a sampled training placement, hands over to the scripted expert after a few steps, and the build writes a
deviation episode (the policy's steps) and a repair episode whose `suffix_start` is the hand-over; the build
summary and `srwm-label inspect` count the hand-over and the expert's recovery; both episodes' stored actions
replay to their stored states in their stored scene, and the repair suffix, executed open loop from the
hand-over state, solves the task."""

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
image_size = 32  # the dataset's; the policy observes at its checkpoint's own 64
use_videos = false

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
anchors_per_episode = 1
types = ["segment_shuffle"]

[policy_rollout]
checkpoint = "{CHECKPOINT}"
handover_step = {HANDOVER}
handover_on = ["dropped", "stalled"]
noise_scale = 0.5
noise_seed = 21
'''


@pytest.mark.sim
@pytest.mark.timeout(1800)  # about 1 CPU minute; a build in a spawned worker on a loaded 2-core machine takes longer
def test_policy_rollout_build_writes_deviation_and_repair_at_the_handover(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from srwm.cli.label import main

    p = tmp_path / "policy_tiny.toml"
    p.write_text(TINY)
    out = tmp_path / "ds"
    assert main(["build", str(p), "--out", str(out)]) == 0  # the command line passes srwm.eval's policy driver
    capsys.readouterr()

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
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "handover  libero_object task 0: 1 policy rollouts, 1 handed over" in text, text

    _replays(out, ds, dev, rep)

    # training windows read the build as they read the deviation source's: repair positives, deviation none
    from srwm.datasets.windows import TrainingWindows, WindowConfig
    from srwm.model.config import cpu_config

    w = TrainingWindows(out, WindowConfig.from_model_config(cpu_config(), cache_dir=str(tmp_path / "frames"),
                                                            progress=False))
    pools = w.anchor_table()["pool"]
    assert len(w) and set(pools) <= {"deviation", "repair"} and "repair" in set(pools)
    item = w[int(np.flatnonzero(pools == "repair")[-1])]
    assert item["meta"]["pool"] == "repair" and float(item["labels"]["mask.action"].max()) == 1.0


def _replays(out, ds, dev, rep):
    from srwm.labeling.sim.scene import REPLAY_TOL, load_episode_scene, make_scene_env, restore_frame

    hf = ds.hf_dataset.with_format("numpy")
    ep_idx = np.asarray(hf["episode_index"])
    sub_all = np.stack(list(hf["action.substeps"]))
    errs = []
    for e in (dev, rep):
        n = e["dataset_episode"]
        scene = load_episode_scene(out, n)
        sub = sub_all[ep_idx == n]
        env = make_scene_env(out, scene)
        nq = env.env.sim.model.nq
        try:
            for t in range(scene.frames):  # every stored transition from its stored state
                restore_frame(env, scene, t, apply=False)
                for a in sub[t]:
                    env.step(a.astype(np.float64))
                errs.append(np.abs(env.env.sim.get_state().flatten()[1:1 + nq] - scene.states[t + 1][1:1 + nq]).max())
            if e is rep:  # the expert's suffix, open loop from the hand-over state, solves the task
                restore_frame(env, scene, e["positive_frame_start"], apply=False)
                for a in sub[e["positive_frame_start"]:].reshape(-1, 7):
                    env.step(a.astype(np.float64))
                assert env.env._check_success()
        finally:
            env.close()
    errs = np.array(errs)
    assert (errs <= REPLAY_TOL).mean() >= 0.99, (np.median(errs), errs.max())


def _build_repair(tmp_path, text, capsys):
    """`srwm-label build` of a one-placement policy_rollout manifest -> its repair episode, policy and hand-over."""
    from srwm.cli.label import main

    p = tmp_path / "m.toml"
    p.write_text(text)
    out = tmp_path / "ds"
    assert main(["build", str(p), "--out", str(out)]) == 0
    capsys.readouterr()
    eps = [json.loads(line) for line in (out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    rep = next(e for e in eps if e["pool"] == "repair")
    return rep, rep["source_info"]["policy"], rep["source_info"]["handover"]


CALIBRATION = ROOT / "bench" / "records" / "libero_object50_test_calibration" / "calibration.json"


@pytest.mark.sim
@pytest.mark.timeout(1800)
def test_a_policy_rollout_deploys_suffix_repair_with_its_calibration(tmp_path, capsys):
    """issue 22: the deviation pool from the rule the test run deploys, not only Candidate 0: K = 4 candidates a
    replan, eta and the call budget from the committed checkpoint's validation calibration."""
    text = TINY.replace(f"handover_step = {HANDOVER}", "handover_step = 16").replace(
        "noise_seed = 21", f'noise_seed = 21\nrule = "suffix_repair"\nK = 4\ncalibration = "{CALIBRATION}"\n'
                           'calibration_generator = "srwm"').replace('types = ["segment_shuffle"]', "types = []")
    rep, pol, h = _build_repair(tmp_path, text, capsys)
    cal = json.loads(CALIBRATION.read_text())["generators"]["srwm"]
    assert (pol["rule"], pol["K"], pol["eta"], pol["max_calls"]) == ("suffix_repair", 4, cal["eta"],
                                                                     cal["max_generation_calls"])
    assert pol["checkpoint_sha256"] == cal["checkpoint_sha256"] and pol["steps"] == h["step"] <= 16
    # every replan scored its K first-pass candidates, and no replan spent more than the calibrated budget
    assert pol["replans"] >= 2 and 4 * pol["replans"] <= pol["generation_calls"] <= 6 * pol["replans"]
    assert rep["window"]["suffix_start"] == h["step"] and rep["success"]


EVAL_RUN = f'''
name = "records_for_a_build"
suite = "libero_object"
tasks = [0]
placement = "sampled"
placement_seeds = [0]
placement_split = "train"
seeds = [0]

[[checkpoints]]
name = "srwm"
path = "{CHECKPOINT}"

[decision]
K = 1
rules = ["candidate0"]
noise_seed = 21
noise_scale = 0.5

[protocol]
step_limit = 110
'''


@pytest.mark.sim
@pytest.mark.timeout(1800)
def test_a_policy_rollout_build_replays_an_evaluators_failed_rollout_into_a_handover_and_a_near_miss(tmp_path, capsys):
    """issue 23 item 3 / issue 22: `policy_rollout.records` turns srwm-eval's records (a rollout from a sampled
    training placement) into deviation, repair and near_miss data without running the model again. The recorded
    rollout stalls at a missed grasp (onset near step 77, as the policy-driven near_miss test's does under the
    same noise seed); the build's policy steps are the record's own, state for state, the labeler's stall trigger
    hands over where the record stood, the expert finishes, and the near_miss row's negative is the record's own
    executed actions from the anchor."""
    import pyarrow.parquet as pq

    from srwm.cli.eval import main as eval_main
    from srwm.eval.handover import RECORD_TOL

    run = tmp_path / "run.toml"
    run.write_text(EVAL_RUN)
    ev = tmp_path / "ev"
    assert eval_main(["run", str(run), "--out", str(ev)]) == 0
    (log,) = (ev / "logs").glob("*.npz")
    recorded = np.load(log)
    assert len(recorded["states"]) == 111  # the 110-step limit, no success

    text = TINY.replace(f'checkpoint = "{CHECKPOINT}"', f'records = "{ev}"').replace(
        f"handover_step = {HANDOVER}", "handover_step = 110\nstall_steps = 10").replace("noise_seed = 21", "").replace(
        'types = ["segment_shuffle"]', 'types = ["near_miss"]')
    rep, pol, h = _build_repair(tmp_path, text, capsys)
    assert pol["record"] == log.name and pol["recorded_steps"] == 110 and not pol["recorded_success"]
    assert (h["reason"], pol["steps"]) == ("stalled", h["step"]) and 0 < h["onset"] < h["step"] < 110, h
    assert pol["max_state_error"] <= RECORD_TOL and pol["chunks"][0] == dict(step=0, executed=8, origin="k0")
    assert rep["success"] and rep["window"]["suffix_start"] == h["step"]

    (r,) = [r for r in pq.read_table(tmp_path / "ds" / "negatives.parquet").to_pylist() if r["type"] == "near_miss"]
    a, H = r["anchor_step"], r["chunk"]
    assert a < h["onset"] and a + H <= h["step"] and r["executed"] and not r.get("dropped")
    np.testing.assert_allclose(np.asarray(r["actions"]).reshape(H, 7), recorded["actions"][a:a + H], atol=1e-6)
    assert json.loads(r["params"])["reason"] == "stalled"
