"""A rollout shard that raises on every attempt is named in the run manifest (JSON and its MCAP copy) with its
checkpoint, task, init slice, attempts and exception text; `srwm-eval run` exits 3 as a build with failed shards
does; `srwm-tables` refuses the run naming the shard (a missing-record reason: `--partial` marks it); a relaunch
replaces the entry, and one that finishes the shard clears it. No simulator: the shard's rollouts
(``sweep.run_group``, what a shard runs) are replaced by a function that raises, in this process (one local
worker runs its rank here)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from srwm.cli.eval import main as eval_main
from srwm.cli.tables import main as tables_main
from srwm.eval import sweep
from srwm.eval.parallel import FAILED_TOPIC, MCAP_NAME
from srwm.eval.rules import Rule
from srwm.eval.runner import Job
from srwm.executors import ShardsIncomplete
from srwm.records import outcomes as R

RUN = """
name = "failing_test"
suite = "libero_spatial"
tasks = [0]
test_inits = [1, 2]
seeds = [0]

[[checkpoints]]
name = "gen"
path = "random:srwm:cpu:0"

[decision]
K = 1
rules = ["candidate0"]
prefix_steps = 8

[protocol]
step_limit = 8
render_size = 64
"""


def _raising(message: str):
    def run_group(args):
        raise RuntimeError(message)

    return run_group


def _mcap(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        f.seek(0)
        attached = {a.name: a.data for a in make_reader(f).iter_attachments()}
        f.seek(0)
        failed = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == FAILED_TOPIC]
    return meta["srwm.eval"], json.loads(attached["run_manifest.json"]), failed


def test_a_failed_shard_is_named_in_the_run_manifest_and_refused_by_tables(tmp_path, monkeypatch, capsys):
    (tmp_path / "run.toml").write_text(RUN)
    out = tmp_path / "out"
    run = ["run", str(tmp_path / "run.toml"), "--out", str(out), "--retries", "1"]
    monkeypatch.setattr(sweep, "run_group", _raising("the policy diverged"))
    assert eval_main(run) == 3
    err = capsys.readouterr().err
    assert "failed shards named in" in err and "shard 0000 (gen task 0 inits 1-2) failed 2 times" in err, err

    (f,) = R.read_manifest(out / R.MANIFEST_NAME).failed_shards
    assert {k: f[k] for k in ("stage", "shard", "checkpoint", "variant", "task", "inits", "rules", "rank",
                              "attempts", "retries", "reason")} == {
        "stage": "rollouts", "shard": 0, "checkpoint": "gen", "variant": "srwm", "task": 0, "inits": [1, 2],
        "rules": ["candidate0:0"], "rank": 0, "attempts": 2, "retries": 1, "reason": "RuntimeError: the policy diverged"}
    assert "the policy diverged" in json.loads(Path(f["failure_file"]).read_text())[0]["traceback"]
    meta, attached, messages = _mcap(out / MCAP_NAME)
    assert meta["failed_shards"] == "1" and messages == [f] and attached["failed_shards"] == [f]

    tables = [str(out), "--from-runs", "--out", str(tmp_path / "tables"), "--no-figures", "--quiet"]
    capsys.readouterr()
    assert tables_main(tables) == 2  # refused, naming the shard and why
    err = capsys.readouterr().err
    assert ("missing: the run's manifest names failed shard 0 (gen task 0 inits 1-2, rollouts stage), after 2 "
            "attempt(s): RuntimeError: the policy diverged") in err, err
    assert tables_main(tables + ["--partial"]) == 0  # a missing-record reason: marked, as missing records are
    assert "failed shard 0" in (tmp_path / "tables" / "table1.md").read_text()

    monkeypatch.setattr(sweep, "run_group", _raising("out of memory"))
    assert eval_main(run + ["--resume"]) == 3  # the relaunch names its own failure, not both
    (f,) = R.read_manifest(out / R.MANIFEST_NAME).failed_shards
    assert f["reason"] == "RuntimeError: out of memory"

    monkeypatch.setattr(sweep, "run_group", lambda args: None)  # the shard finishes (a stand-in writes nothing)
    assert eval_main(run + ["--resume"]) == 0
    assert R.read_manifest(out / R.MANIFEST_NAME).failed_shards == ()
    assert "failed_shards" not in json.loads((out / R.MANIFEST_NAME).read_text())  # as manifests were before
    meta, _, messages = _mcap(out / MCAP_NAME)
    assert meta["failed_shards"] == "0" and messages == []


def test_the_shards_of_a_rank_that_never_finished_are_named(tmp_path):
    jobs = [Job("gen", t, i, 0, Rule("candidate0")) for t in (0, 1) for i in (0, 1)]
    shards = sweep.plan_shards(jobs, inits_per_shard=1)  # 4 shards: (task 0, init 0), (0, 1), (1, 0), (1, 1)
    failure = {"shard": shards[0].name, "rank": 0, "attempts": 3, "reason": "ValueError: x"}
    named = sweep.name_failed_shards(ShardsIncomplete("rollouts", [failure], [0, 1]), shards, 2, tmp_path)
    assert [(n["shard"], n["task"], n["inits"], n["attempts"]) for n in named] == [
        (0, 0, [0], 3), (2, 1, [0], None), (3, 1, [1], None)]  # rank 1 (shards 2, 3) was killed
    assert "rank 1 did not finish" in named[1]["reason"]
    (fin,) = sweep.name_failed_shards(ShardsIncomplete("finish", [], [0]), shards, 1, tmp_path)
    assert fin["shard"] == "finish" and fin["attempts"] is None


@pytest.mark.parametrize("bad", [{"stage": "rollouts"}, {"shard": 0, "reason": "x", "attempts": 1}])
def test_a_manifest_failed_shard_must_name_its_stage_shard_reason_and_attempts(tmp_path, bad):
    data = {"run_id": "r", "kind": "eval", "run_config_path": "x.toml", "run_config_sha256": "ab", "run_config": {},
            "checkpoints": {}, "failed_shards": [bad]}
    (tmp_path / R.MANIFEST_NAME).write_text(json.dumps(data))
    with pytest.raises(R.RecordError, match=r"failed_shards\[0\]: lacks"):
        R.read_manifest(tmp_path)
