"""A sharded build (datatrove's local executor, one rank a task; and on a one-machine Ray) equals the
single-process build of the same two-task manifest, and a shard killed mid-build is the only one a relaunch
runs, merging to the same dataset.

The manifest is smoke.toml with libero_spatial tasks 0 and 1 (one sampled placement each, 64x64)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dataset_compare import differences
from srwm.cli.label import main
from srwm.datasets.manifest import load_manifest
from srwm.datasets.provenance import read_provenance
from srwm.datasets.writer import build_dataset, staging_dir

pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def two_tasks(tmp_path_factory) -> Path:
    man = tmp_path_factory.mktemp("two") / "two.toml"
    man.write_text((ROOT / "data_manifests" / "smoke.toml").read_text().replace("indices = [0]", "indices = [0, 1]"))
    return man


@pytest.fixture(scope="module")
def single(two_tasks, tmp_path_factory) -> Path:
    """The single-process build: one local worker, one rank writing one dataset (no merge)."""
    out = build_dataset(load_manifest(two_tasks), tmp_path_factory.mktemp("single") / "two", log=lambda *a: None)
    assert json.loads((out / "meta" / "srwm.json").read_text())["build"]["executor"]["tasks"] == 1
    return out


def test_sharded_build_equals_the_single_process_build(single, two_tasks, tmp_path):
    out, logs = tmp_path / "sharded", tmp_path / "logs"
    assert main(["build", str(two_tasks), "--out", str(out), "--executor", "local", "--tasks", "2", "--workers", "2",
                 "--logging-dir", str(logs)]) == 0
    assert differences(single, out) == []
    build = json.loads((out / "meta" / "srwm.json").read_text())["build"]
    assert build["executor"] == dict(kind="local", workers=2, tasks=2, retries=2)
    assert [(s["suite"], s["task_id"], s["units"]) for s in build["shards"]] == [
        ("libero_spatial", 0, {"train/expert": [0]}), ("libero_spatial", 1, {"train/expert": [0]})]
    assert sorted(read_provenance(out / "provenance.mcap")["metadata"]["srwm.shards"]) == ["0000", "0001"]
    for stage, ranks in (("generate", 2), ("write", 2), ("merge", 1)):  # datatrove's markers, one a rank
        assert sorted(p.name for p in (logs / stage / "completions").iterdir()) == [f"{r:05d}" for r in range(ranks)]
    assert not staging_dir(out).exists()


def test_ray_build_equals_the_single_process_build(single, two_tasks, tmp_path):
    """The same two shards on a one-machine Ray (``ray.init(num_cpus=2)``: the executor's default with no
    RAY_ADDRESS) merge to the same dataset as the single-process build."""
    import ray

    out = tmp_path / "ray"
    try:
        assert main(["build", str(two_tasks), "--out", str(out), "--executor", "ray", "--tasks", "2", "--workers", "2",
                     "--logging-dir", str(tmp_path / "logs")]) == 0
        assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2
    finally:
        ray.shutdown()
    assert differences(single, out) == []
    build = json.loads((out / "meta" / "srwm.json").read_text())["build"]
    assert build["executor"] == dict(kind="ray", workers=2, tasks=2, retries=2)
    assert sorted(read_provenance(out / "provenance.mcap")["metadata"]["srwm.shards"]) == ["0000", "0001"]


def _wait_for(path: Path, proc, timeout: float) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        assert proc.poll() is None, f"the build exited ({proc.returncode}) before {path} appeared"
        assert time.time() < deadline, f"no {path} after {timeout} s"
        time.sleep(0.2)


def test_killed_shard_is_the_only_one_rerun_and_merges_the_same(single, two_tasks, tmp_path):
    out, logs = tmp_path / "killed", tmp_path / "logs"
    args = ["build", str(two_tasks), "--out", str(out), "--tasks", "2", "--workers", "1", "--logging-dir", str(logs)]
    proc = subprocess.Popen([sys.executable, "-m", "srwm.cli.label", *args], start_new_session=True,
                            env={**os.environ, "MUJOCO_GL": "egl"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:  # one worker: shard 0 (rank 0) finishes, then shard 1 starts in the same process
        _wait_for(logs / "generate" / "completions" / "00000", proc, 600)
        _wait_for(logs / "generate" / "logs" / "task_00001.log", proc, 60)
        time.sleep(3)  # inside shard 1's episode
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    cache = staging_dir(out) / "cache"
    assert not out.exists()
    assert sorted(p.name for p in (logs / "generate" / "completions").iterdir()) == ["00000"]
    assert (cache / "shard_0000.json").exists() and not (cache / "shard_0001.json").exists()
    assert not (cache / "episode_000001.npz").exists()  # shard 1's episode: not half-written, not there
    rank0_log = (logs / "generate" / "logs" / "task_00000.log").read_text()
    with np.load(cache / "episode_000000.npz") as z:
        shard0_seconds = json.loads(str(z["meta"]))["seconds"]  # its generation wall time: a rerun changes it

    assert main([*args, "--resume"]) == 0
    assert (logs / "generate" / "logs" / "task_00000.log").read_text() == rank0_log  # rank 0 never ran again
    assert "Processing done for rank=1" in (logs / "generate" / "logs" / "task_00001.log").read_text()
    first = json.loads((out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()[0])
    assert (first["task_id"], first["seconds"]) == (0, shard0_seconds)  # shard 0's episode is the first launch's
    assert differences(single, out) == []
