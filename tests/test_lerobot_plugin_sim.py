"""LeRobot's own CLIs on srwm artefacts (issue 25): `lerobot-eval --env.type=libero` runs a freshly trained cpu
SR-WM checkpoint through the plugin (one LIBERO episode, short step limit), and `lerobot-train` trains LeRobot's
Diffusion Policy on the smoke build. Nothing is installed or downloaded (HF_HUB_OFFLINE, no pretrained backbone)."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

BIN = Path(sys.executable).parent


def run(args, timeout=900):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True, env=env, timeout=timeout)


def test_lerobot_eval_runs_an_srwm_checkpoint(train_smoke, tmp_path):
    run_dir = train_smoke(tmp_path / "run")
    pm = run_dir / "checkpoints" / "last" / "pretrained_model"
    assert (pm / "config.json").is_file() and (pm / "model.safetensors").is_file()
    out = tmp_path / "eval"
    r = run(["lerobot-eval", f"--policy.path={pm}", "--env.type=libero", "--env.task=libero_object",
             "--env.task_ids=[0]", "--eval.n_episodes=1", "--eval.batch_size=1", "--env.episode_length=20",
             "--env.observation_height=64", "--env.observation_width=64", "--policy.device=cpu",
             f"--output_dir={out}"])
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-4000:]
    assert "Imported third-party plugin: lerobot_policy_srwm" in log
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"], len(task["metrics"]["successes"])) == ("libero_object", 0, 1)
    assert "at most 20 steps" in log  # the step limit reached LeRobot's env
    from lerobot_policy_srwm.agreement import lerobot_successes

    # the agreement check reads this real eval_info.json: episode 0 of task 0 is official init 0
    assert lerobot_successes(out) == {("libero_object", 0, 0): bool(task["metrics"]["successes"][0])}
    # LeRobot's processor files were written beside srwm's config.json; srwm's loader still reads the folder
    assert (pm / "policy_preprocessor.json").is_file() and (pm / "policy_postprocessor.json").is_file()
    from srwm.eval.policy import load_generator

    assert load_generator(str(pm)).variant == "srwm"


def test_lerobot_train_diffusion_on_the_smoke_build(lerobot_trained):
    out, r = lerobot_trained("diffusion")  # conftest: lerobot-train, 2 steps, documented flags only
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-4000:]
    ck = out / "checkpoints" / "000002" / "pretrained_model"
    cfg = json.loads((ck / "config.json").read_text())
    assert cfg["type"] == "diffusion" and cfg["pretrained_backbone_weights"] is None
    assert (ck / "model.safetensors").stat().st_size > 0 and (ck / "policy_preprocessor.json").is_file()
    assert (out / "checkpoints" / "last").resolve() == (out / "checkpoints" / "000002").resolve()
    losses = [float(x) for x in re.findall(r"step:\d+ .*?loss:([0-9.eE+-]+)", log)]
    assert len(losses) == 2 and all(math.isfinite(x) for x in losses)


def test_lerobot_train_srwm_writes_a_checkpoint_srwm_reads(smoke_dataset, tmp_path):
    """`lerobot-train --policy.type=srwm`: a fresh cpu SR-WM fine-tuned by SrwmPolicy.forward (the FM loss) under
    LeRobot's trainer; the checkpoint it writes is srwm's format (srwm's loader reads it, with the dataset's stats)."""
    out = tmp_path / "srwm"
    r = run(["lerobot-train", f"--dataset.root={smoke_dataset}", "--dataset.repo_id=srwm/smoke", "--policy.type=srwm",
             "--policy.push_to_hub=false", "--policy.device=cpu", "--steps=2", "--batch_size=2", "--num_workers=0",
             "--save_freq=2", "--log_freq=1", "--wandb.enable=false", f"--output_dir={out}"])
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-4000:]
    assert len(re.findall(r"fm_loss:[0-9.]+", log)) == 2
    from srwm.eval.policy import load_generator

    gen = load_generator(str(out / "checkpoints" / "last" / "pretrained_model"))
    stats = json.loads((smoke_dataset / "meta" / "stats.json").read_text())
    assert gen.variant == "srwm"
    assert abs(float(gen.model.action_std[0]) - max(stats["action"]["std"][0], 1e-2)) < 1e-6
