"""bench/train_step.py --record: TrainCostRecords Table 7 reads, merged into an existing cost file (no model run)."""

import argparse
import importlib.util
from pathlib import Path

import pytest

from srwm.records.outcomes import TrainCostRecord, read_costs, write_costs

spec = importlib.util.spec_from_file_location("train_step_bench", Path(__file__).parents[1] / "bench" / "train_step.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def _res(ms, mb, params):
    return {"wall_ms": 2 * ms, "cpu_ms": ms, "peak_mb": mb, "params": params, "params_trainable": params}


def test_record_writes_one_row_per_variant_and_repeat_and_keeps_inference_fields(tmp_path):
    path = tmp_path / "train.cost.parquet"
    # an inference bench wrote repeat 0 of SR-WM first: its generation / scoring times must survive
    write_costs(path, [TrainCostRecord(run_id="cost-srwm", variant="srwm", repeat=0, params_total=1, params_trainable=1,
                                       hardware="cpu: x", generation_ms=12.5, scoring_ms=3.0)])
    args = argparse.Namespace(device="cpu", threads=1, batch=16)
    runs = {"srwm": [_res(400.0, 1024.0, 1041267), _res(410.0, 1030.0, 1041267)],
            "lewm_fm": [_res(300.0, 512.0, 605904), _res(290.0, 500.0, 605904)]}
    bench.write_record(str(path), runs, args, "cpu_ms")
    rows = {r.key(): r for r in read_costs(path)}
    assert set(rows) == {("cost-srwm", "srwm", 0), ("cost-srwm", "srwm", 1),
                         ("cost-lewm_fm", "lewm_fm", 0), ("cost-lewm_fm", "lewm_fm", 1)}
    s0 = rows[("cost-srwm", "srwm", 0)]
    assert s0.generation_ms == 12.5 and s0.scoring_ms == 3.0  # kept
    assert s0.train_step_ms == 400.0 and s0.peak_train_memory_gb == pytest.approx(1.0) and s0.train_batch_size == 16
    assert s0.params_total == 1041267 and s0.hardware.startswith("cpu: ") and s0.precision == "fp32"
    assert rows[("cost-lewm_fm", "lewm_fm", 1)].train_step_ms == 290.0
    assert rows[("cost-lewm_fm", "lewm_fm", 1)].generation_ms is None
