"""The shared record schema (srwm/records/outcomes.py): round trips, atomic writes, validation errors naming file/field."""

from __future__ import annotations

import dataclasses
import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from srwm.records import outcomes as R


def _rollout(**kw) -> R.RolloutRecord:
    base = dict(run_id="run-a", checkpoint_sha256="ab" * 32, variant="srwm", rule=R.SELECTOR, K=4,
                suite="libero_object", task_index=0, task_name="pick_up_the_soup", init_index=3, env_seed=7,
                success=True, steps=120, step_limit=280, generation_calls=30, call_budget=8, replans=30,
                candidate_noise_seeds=(1, 2, 3, 4), first_violation_segment=2, first_violation_step=40,
                hardware="cpu:test", threshold_selection_split="val", **R.latency_summary([10.0, 20.0, 30.0]))
    base.update(kw)
    return R.RolloutRecord(**base)


def test_rollouts_round_trip(tmp_path):
    recs = [_rollout(), _rollout(init_index=4, success=False, first_violation_segment=None,
                                 first_violation_step=None, rule=R.FIXED, candidate_id=2)]
    path = R.write_rollouts(tmp_path / "r" / "a.rollouts.parquet", recs)
    back = R.read_rollouts([path])
    assert back == recs
    assert back[0].latency_p50_ms == 20.0 and back[0].candidate_noise_seeds == (1, 2, 3, 4)
    # nothing else (no temp file) is left beside it
    assert [p.name for p in path.parent.iterdir()] == ["a.rollouts.parquet"]
    meta = pq.read_schema(path).metadata
    assert meta[b"srwm.kind"] == b"RolloutRecord"
    assert meta[b"srwm.record_schema_version"] == str(R.RECORD_SCHEMA_VERSION).encode()


def test_validation_and_costs_round_trip(tmp_path):
    v = [R.ValidationRecord(run_id="t", variant="srwm", seed=0, step=s, epoch=s // 10, role_error=0.1,
                            shuffle_gap=0.05, rank_acc=0.7, n_pairs=10) for s in (10, 20)]
    p = R.append_validation(tmp_path / "log.validation.parquet", v[:1])
    R.append_validation(p, v[1:])
    assert R.read_validation(p) == v
    with pytest.raises(R.RecordError, match="rows 0 and 2 are the same ValidationRecord"):
        R.append_validation(p, v[:1])
    c = [R.TrainCostRecord(run_id="c", variant="srwm", repeat=i, params_total=10, params_trainable=8,
                           hardware="H100", generation_ms=None, scoring_ms=1.0 + i) for i in range(3)]
    assert R.read_costs(R.write_costs(tmp_path / "x.cost.parquet", c)) == c


def test_manifest_round_trip_and_discovery(tmp_path):
    m = R.RunManifest(run_id="run-a", kind="eval", run_config_path="data_manifests/runs/x.toml",
                      run_config_sha256="cd" * 32, run_config={"suite": "libero_object", "K": 4},
                      checkpoints={"srwm": "ab" * 32}, suite="libero_object", tasks=(0, 1),
                      init_indices={"0": [0, 1], "1": [0, 1]}, env_seeds=(7,), rules=(R.CANDIDATE0, R.SELECTOR),
                      K=(4,), call_budget=8, package_versions={"torch": "2.x"}, git_commit="deadbeef")
    (tmp_path / "run-a").mkdir()
    path = R.write_manifest(tmp_path / "run-a", m)
    assert path.name == R.MANIFEST_NAME and R.read_manifest(tmp_path / "run-a") == m
    R.write_rollouts(tmp_path / "run-a" / "records" / "t0.rollouts.parquet", [_rollout()])
    (tmp_path / "run-a" / "records" / ".t1.rollouts.parquet.x.tmp").write_bytes(b"partial")
    found = R.find_records([tmp_path / "run-a"])
    assert [p.name for p in found.rollouts] == ["t0.rollouts.parquet"]
    assert [p.name for p in found.manifests] == [R.MANIFEST_NAME]
    again = R.find_records([tmp_path / "run-a", tmp_path, tmp_path / "run-a" / "records"])
    assert len(again.rollouts) == 1 and len(again.manifests) == 1  # overlapping dirs: each file once
    with pytest.raises(R.RecordError, match="no such run directory"):
        R.find_records([tmp_path / "nope"])
    bad = json.loads(path.read_text())
    bad["rules"] = ["selector", "magic"]
    path.write_text(json.dumps(bad))
    with pytest.raises(R.RecordError, match=r"run_manifest\.json: rules: unknown rule 'magic'"):
        R.read_manifest(path)


@pytest.mark.parametrize("change, message", [
    (dict(rule="best_guess"), "rule: 'best_guess' is not one of"),
    (dict(steps=300), r"steps: 300 is outside 0..step_limit \(280\)"),
    (dict(rule=R.FIXED), "candidate_id: rule 'fixed' needs"),
    (dict(candidate_id=4), "candidate_id: 4 is outside 0..K-1"),
    (dict(success="yes"), "success: bool expected"),
    (dict(run_id=""), "run_id: must not be empty"),
    (dict(init_kind="random"), "init_kind: 'random' is not one of official, sampled"),
    (dict(candidate_noise_seeds=(1, 2)), "candidate_noise_seeds: 2 seeds for K=4"),
    (dict(checkpoint_selection_split="tests"), "checkpoint_selection_split: 'tests' is not one of"),
])
def test_write_refuses_bad_rows_naming_file_row_field(tmp_path, change, message):
    path = tmp_path / "bad.rollouts.parquet"
    with pytest.raises(R.RecordError, match=message) as e:
        R.write_rollouts(path, [_rollout(), _rollout(init_index=9, **change)])
    assert str(path) in str(e.value) and "row 1" in str(e.value)
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_read_refuses_foreign_and_tampered_files(tmp_path):
    good = R.write_rollouts(tmp_path / "g.rollouts.parquet", [_rollout()])
    with pytest.raises(R.RecordError, match="holds RolloutRecord, expected ValidationRecord"):
        R.read_validation(good)
    # a column dropped: named
    t = pq.read_table(good)
    pq.write_table(t.drop(["env_seed"]), tmp_path / "d.rollouts.parquet")
    with pytest.raises(R.RecordError, match=r"d\.rollouts\.parquet: missing field\(s\) env_seed"):
        R.read_rollouts(tmp_path / "d.rollouts.parquet")
    # a value that breaks the schema: file, row and field named
    cols = t.to_pydict()
    cols["rule"] = ["oracle"]
    pq.write_table(pa.table(cols, schema=t.schema), tmp_path / "e.rollouts.parquet")
    with pytest.raises(R.RecordError, match=r"e\.rollouts\.parquet: row 0: rule: 'oracle' is not one of"):
        R.read_rollouts(tmp_path / "e.rollouts.parquet")
    (tmp_path / "z.rollouts.parquet").write_bytes(b"not parquet")
    with pytest.raises(R.RecordError, match="not a readable parquet file"):
        R.read_rollouts(tmp_path / "z.rollouts.parquet")
    with pytest.raises(R.RecordError, match="must be named"):
        R.write_rollouts(tmp_path / "x.parquet", [_rollout()])


def test_duplicate_rollout_in_one_write_is_refused(tmp_path):
    with pytest.raises(R.RecordError, match="rows 0 and 1 are the same RolloutRecord"):
        R.write_rollouts(tmp_path / "d.rollouts.parquet", [_rollout(), _rollout(success=False)])


def test_schema_is_nullable_only_where_optional():
    schema = R.arrow_schema(R.RolloutRecord)
    assert not schema.field("success").nullable and schema.field("first_violation_segment").nullable
    assert schema.field("candidate_noise_seeds").type == pa.list_(pa.int64())
    assert {f.name for f in dataclasses.fields(R.RolloutRecord)} == set(schema.names)
