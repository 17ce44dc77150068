"""An evaluation sweep on datatrove: the same run config on the local executor (two worker processes) and on the
Ray executor (a one-machine Ray, ``ray.init(num_cpus=2)``) writes identical rollout records; shards are
(checkpoint, task, init slice, rules) and each loads its own policy in its own process."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from srwm.eval.parallel import evaluate
from srwm.eval.protocol import load_run_config
from srwm.executors import ExecutorSpec
from srwm.records import outcomes as R

pytestmark = pytest.mark.sim

RUN = """
name = "sweep_test"
suite = "libero_spatial"
tasks = [0]
test_inits = [1, 2]
seeds = [0]

[[checkpoints]]
name = "srwm"
path = "{ckpt}"

[decision]
K = 2
rules = ["candidate0", "fixed", "selector"]
prefix_steps = 8

[protocol]
step_limit = 12
render_size = 64
"""

# what differs between two runs of the same rollout: wall-clock time and the model's latency
TIMING = ("wall_time_s", "latency_mean_ms", "latency_p50_ms", "latency_p95_ms", "latency_max_ms")


@pytest.fixture(scope="module")
def run_config(train_smoke, tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    ckpt = train_smoke(d / "train")
    (d / "run.toml").write_text(RUN.format(ckpt=ckpt))
    return load_run_config(d / "run.toml")


def _records(out: Path) -> dict[str, dict]:
    rows = R.read_rollouts(sorted((out / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}")))
    return {r.key(): {k: v for k, v in dataclasses.asdict(r).items() if k not in TIMING} for r in rows}


def test_ray_and_local_sweeps_write_identical_records(run_config, tmp_path):
    import ray

    local = evaluate(run_config, tmp_path / "local", executor=ExecutorSpec("local", workers=2), inits_per_shard=1)
    try:
        on_ray = evaluate(run_config, tmp_path / "ray", executor=ExecutorSpec("ray", workers=2), inits_per_shard=1)
        assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2
    finally:
        ray.shutdown()
    for s in (local, on_ray):  # 2 inits x (candidate0, fixed 1, selector), one shard an init, one rank a shard
        assert (s["jobs"], s["ran"], s["rows"], s["shards"], s["tasks"]) == (6, 6, 6, 2, 2), s
    a, b = _records(tmp_path / "local"), _records(tmp_path / "ray")
    assert len(a) == 6 and a == b
    assert {(r["init_index"], r["rule"]) for r in a.values()} == {(i, r) for i in (1, 2)
                                                                 for r in ("candidate0", "fixed", "selector")}
    for out in (tmp_path / "local", tmp_path / "ray"):
        logs = out / "datatrove" / "rollouts"
        assert sorted(p.name for p in (logs / "completions").iterdir()) == ["00000", "00001"]
        plan = json.loads((logs / "plan.json").read_text())
        assert [(s["task"], s["inits"], s["rollouts"]) for s in plan["shards"]] == [(0, [1], 3), (0, [2], 3)]
        assert (out / "run_manifest.mcap").exists()  # the finishing stage ran
    # a relaunch runs nothing: every rank's marker stands and every record is there
    again = evaluate(run_config, tmp_path / "local", resume=True, executor=ExecutorSpec("local", workers=2),
                     inits_per_shard=1)
    assert again["ran"] == 0 and _records(tmp_path / "local") == a
