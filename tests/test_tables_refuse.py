"""Every fail-closed rule of srwm-tables triggers, and its message names table, cell, run and what is wrong."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from srwm.cli.tables import main as tables_main
from srwm.records import outcomes as R
from srwm.eval.tables import TableRefused, build_table, check, load_store, table1_for_runs, to_markdown
from srwm.eval.tables.specs import SpecError, table_spec_from_dict
from test_tables import LEWM, SHORT, SRWM, SUITES, UNITS, _costs, _table7, _validation, table1_dict, write_run

OBJ_SEL = "SR-WM | Semantic selector / libero_object"


def _default_runs(root: Path, **srwm_obj_kw) -> None:
    for s in SUITES:
        kw = srwm_obj_kw if s == "libero_object" else {}
        write_run(root, f"eval-srwm-{SHORT[s]}", "srwm", s, SRWM[s], **kw)
        write_run(root, f"eval-lewm_fm-{SHORT[s]}", "lewm_fm", s, LEWM[s])


def _refusal(root: Path, spec: dict | None = None, partial: bool = False) -> TableRefused:
    table = build_table(table_spec_from_dict(spec or table1_dict()), load_store([root]))
    with pytest.raises(TableRefused) as e:
        check(table, partial)
    return e.value


def _has(err: TableRefused, kind: str, cell: str, run: str | None, text: str) -> None:
    hits = [p for p in err.problems if p.kind == kind and cell in p.cell and (run is None or p.run == run)
            and text in p.message]
    assert hits, f"no {kind} problem on [{cell}] run {run} with {text!r} in:\n{err}"
    msg = str(hits[0])
    assert msg.startswith(f"table {hits[0].table}, cell [") and kind in msg and text in msg
    if run:
        assert f"run {run!r}" in msg


def test_missing_run(tmp_path):
    _default_runs(tmp_path)
    spec = table1_dict()
    spec["rows"][3]["runs"]["libero_object"] = "eval-srwm-obj-v2"  # the registered run was never run
    err = _refusal(tmp_path, spec)
    _has(err, "missing", OBJ_SEL, "eval-srwm-obj-v2", "no records of this run under")
    assert len(err.problems) == 1  # nothing else is wrong; the average's gap is the column's, not repeated


def test_missing_rollouts_refuse_and_partial_marks_them(tmp_path, capsys):
    _default_runs(tmp_path)
    path = next((tmp_path / "eval-srwm-obj").rglob("*.rollouts.parquet"))
    recs = [r for r in R.read_rollouts(path) if not (r.rule == R.SELECTOR and r.init_index == 1 and r.task_index == 1)]
    R.write_rollouts(path, recs)
    err = _refusal(tmp_path)
    _has(err, "missing", OBJ_SEL, "eval-srwm-obj", "1 of 4 registered rollouts have no record: "
                                                   "libero_object task 1 init 1 seed 0")
    table = build_table(table_spec_from_dict(table1_dict()), load_store([tmp_path]))
    md = to_markdown(check(table, partial=True), partial=True)
    line = next(ln for ln in md.splitlines() if ln.startswith("| SR-WM") and "Semantic selector" in ln)
    assert "MISSING [1]" in line and "MISSING [2]" in line and line.count("MISSING") == 2
    assert "[1] table 1, cell(s) [SR-WM | Semantic selector / libero_object]: run 'eval-srwm-obj': missing: 1 of 4" in md
    assert "[2] table 1, cell(s) [SR-WM | Semantic selector / average]: missing: needs every column of its row " \
           "(missing: libero_object)" in md
    # the same through the CLI on the runs' registered config: refused (exit 2) unless --partial
    assert tables_main([str(tmp_path), "--from-runs", "--out", str(tmp_path / "o"), "--no-figures"]) == 2
    assert "1 of 4 registered rollouts have no record" in capsys.readouterr().err
    assert tables_main([str(tmp_path), "--from-runs", "--partial", "--out", str(tmp_path / "o"),
                        "--no-figures"]) == 0
    assert "MISSING [1]" in capsys.readouterr().out and (tmp_path / "o" / "table1.md").is_file()


def test_oracle_missing_streams_named_once_per_set(tmp_path):
    _default_runs(tmp_path)
    path = next((tmp_path / "eval-srwm-obj").rglob("*.rollouts.parquet"))
    gone = {(0, 0), (0, 1), (1, 0)}  # (task, init): streams 2 and 3 never ran there
    recs = [r for r in R.read_rollouts(path)
            if not (r.rule == R.FIXED and r.candidate_id in (2, 3) and (r.task_index, r.init_index) in gone)]
    R.write_rollouts(path, recs)
    err = _refusal(tmp_path)
    oracle = [p for p in err.problems if "Oracle@4 / libero_object" in p.cell and "lacks" in p.message]
    assert len(oracle) == 1  # one line for the three units, not one per unit
    _has(err, "missing", "SR-WM | Oracle@4 / libero_object", "eval-srwm-obj",
         "Oracle@4 lacks fixed stream(s) [2, 3] on 3 unit(s): libero_object task 0 init 0 seed 0, "
         "libero_object task 0 init 1 seed 0, libero_object task 1 init 0 seed 0")


def test_duplicated_run_and_duplicated_rollouts(tmp_path):
    _default_runs(tmp_path)
    shutil.copytree(tmp_path / "eval-srwm-spa", tmp_path / "again" / "eval-srwm-spa")
    err = _refusal(tmp_path)
    _has(err, "duplicated", "SR-WM | Candidate 0 / libero_spatial", "eval-srwm-spa", "run manifest appears 2 times")
    _has(err, "duplicated", "libero_spatial", "eval-srwm-spa", "appears 2 times: in ")
    # one rollout written again into a second shard of the same run
    one = [r for r in R.read_rollouts(next((tmp_path / "eval-srwm-obj").rglob("*.parquet")))
           if r.rule == R.RANDOM][:1]
    R.write_rollouts(tmp_path / "eval-srwm-obj" / "records" / "shard1.rollouts.parquet", one)
    err = _refusal(tmp_path)
    _has(err, "duplicated", "SR-WM | Random@4 / libero_object", "eval-srwm-obj", "rollout (variant=srwm, rule=random")


@pytest.mark.parametrize("field, what", [("checkpoint_selection_split", "checkpoint"),
                                         ("threshold_selection_split", "threshold"),
                                         ("fixed_id_selection_split", "fixed id")])
def test_selected_on_test_inits(tmp_path, field, what):
    _default_runs(tmp_path, **{field: "test"})
    err = _refusal(tmp_path)
    _has(err, "test-selected", OBJ_SEL, "eval-srwm-obj", f"its {what} was selected on test inits")


def test_best_fixed_without_selection_split(tmp_path):
    root = tmp_path
    _default_runs(root)
    write_run(root, "eval-fixed", "srwm", "libero_object", {(R.BEST_FIXED, 2): [0, 0, 0, 0]},
              fixed_id_selection_split=None)
    spec = table1_dict(columns=[{"id": "libero_object", "suite": "libero_object"}], average=False, comparisons=[],
                       ladder=[], rows=[{"label": ["SR-WM", "Best fixed"], "variant": "srwm", "rule": "best_fixed",
                                         "run": "eval-fixed"}])
    _has(_refusal(root, spec), "test-selected", "SR-WM | Best fixed / libero_object", "eval-fixed",
         "best fixed id without a recorded selection split")


def test_rollouts_on_sampled_inits_in_a_test_table(tmp_path):
    _default_runs(tmp_path, init_kind="sampled")
    _has(_refusal(tmp_path), "unregistered", OBJ_SEL, "eval-srwm-obj", "4 test rollout(s) on sampled placements")
    # validation rollouts beside the test ones are not read; with no test rows the cell is missing
    root = tmp_path / "v"
    _default_runs(root, init_kind="sampled", split="val")
    _has(_refusal(root), "missing", OBJ_SEL, "eval-srwm-obj", "no rollouts with variant=srwm, rule=selector, K=4, "
                                                             "mask=none, split=test")


def test_mismatched_init_or_seed_lists_across_compared_rows(tmp_path):
    _default_runs(tmp_path)
    spec = table1_dict()
    spec["rows"][3]["inits"] = {"libero_object": [0], "libero_spatial": [0, 1]}  # selector: fewer inits
    err = _refusal(tmp_path, spec)
    _has(err, "mismatch", OBJ_SEL, None, "on different inits/seeds")
    spec = table1_dict()
    spec["rows"][1]["seeds"] = [0, 1]
    _has(_refusal(tmp_path, spec), "mismatch", "libero_object", None, "on different inits/seeds")


def test_unregistered_units(tmp_path):
    units = UNITS + [(0, 7, 0)]
    streams = {k: v + [1] for k, v in SRWM["libero_object"].items()}
    write_run(tmp_path, "eval-srwm-obj", "srwm", "libero_object", streams, units=units)
    spec = table1_dict(columns=[{"id": "libero_object", "suite": "libero_object"}], average=False, comparisons=[],
                       ladder=[])
    spec["rows"] = [r for r in spec["rows"] if r["variant"] == "srwm"]
    _has(_refusal(tmp_path, spec), "unregistered", OBJ_SEL, "eval-srwm-obj",
         "units the table spec does not register: libero_object task 0 init 7 seed 0")
    # registered in the table spec but not in the run's own manifest: the run picked its inits afterwards
    write_run(tmp_path, "eval-srwm-obj", "srwm", "libero_object", SRWM["libero_object"],
              manifest={"init_indices": {"0": [0], "1": [0, 1]}})
    _has(_refusal(tmp_path, spec), "unregistered", OBJ_SEL, "eval-srwm-obj",
         "inits the run's manifest did not register: libero_object task 0 init 1")


def test_budget_rules(tmp_path):
    _default_runs(tmp_path, generation_calls=81)  # 8 calls per replan x 10 replans registered
    _has(_refusal(tmp_path), "budget", "SR-WM | + suffix repair / libero_object", "eval-srwm-obj",
         "exceed the registered budget of 8 calls per replan")
    root = tmp_path / "b"
    _default_runs(root)
    path = next((root / "eval-srwm-spa").rglob("*.parquet"))
    recs = [r.__class__(**{**r.__dict__, "call_budget": 12}) if r.rule == R.SUFFIX_REPAIR else r
            for r in R.read_rollouts(path)]
    R.write_rollouts(path, recs)
    _has(_refusal(root), "budget", "libero_spatial", "eval-srwm-spa", "repair and resampling need the same budget")


def test_candidate_noise_and_checkpoint_mismatch(tmp_path):
    _default_runs(tmp_path)
    path = next((tmp_path / "eval-srwm-obj").rglob("*.parquet"))
    recs = [r.__class__(**{**r.__dict__, "candidate_noise_seeds": (9, 9, 9, 9)}) if r.rule == R.SELECTOR else r
            for r in R.read_rollouts(path)]
    R.write_rollouts(path, recs)
    _has(_refusal(tmp_path), "mismatch", OBJ_SEL, "eval-srwm-obj", "candidate noise seeds differ from")
    root = tmp_path / "c"
    _default_runs(root)
    write_run(root, "eval-srwm-obj", "srwm", "libero_object", SRWM["libero_object"],
              manifest={"checkpoints": {"srwm": "other-sha"}})
    _has(_refusal(root), "mismatch", OBJ_SEL, "eval-srwm-obj", "but the manifest registered other-sha")


def test_run_without_manifest(tmp_path):
    _default_runs(tmp_path)
    (tmp_path / "eval-lewm_fm-spa" / R.MANIFEST_NAME).unlink()
    _has(_refusal(tmp_path), "missing", "LeWM latent + FM | Candidate 0 / libero_spatial", "eval-lewm_fm-spa",
         "no run_manifest.json")


def test_mixed_hardware_in_table7(tmp_path):
    _costs(tmp_path, "cost-srwm", "srwm", hardware="H100")
    _costs(tmp_path, "cost-world", "world", hardware="A100-40GB")
    table = build_table(_table7(), load_store([tmp_path]))
    with pytest.raises(TableRefused) as e:
        check(table, partial=True)  # not a missing cell: --partial does not let it through
    _has(e.value, "hardware", "SR-WM world / total", "cost-world", "measured on A100-40GB (fp32) but row "
                                                                   "'SR-WM + FM' on H100 (fp32)")


def test_table7_matched_protocol(tmp_path):
    _costs(tmp_path, "cost-srwm", "srwm")
    _costs(tmp_path, "cost-world", "world", train_batch_size=16)
    with pytest.raises(TableRefused) as e:
        check(build_table(_table7(), load_store([tmp_path])))
    _has(e.value, "mismatch", "SR-WM world / memory", "cost-world", "= (16, 1, 100, 4) but row 'SR-WM + FM' with "
                                                                    "(32, 1, 100, 4)")


def test_table7_repeats_and_parameter_counts(tmp_path):
    _costs(tmp_path, "cost-srwm", "srwm", n=2)
    _costs(tmp_path, "cost-world", "world")
    table = build_table(_table7(), load_store([tmp_path]))
    with pytest.raises(TableRefused) as e:
        check(table)
    _has(e.value, "missing", "SR-WM + FM / memory", "cost-srwm", "2 repeats recorded, the spec registers 3")
    rows = R.read_costs(tmp_path / "cost-world" / "c.cost.parquet")
    rows[1] = R.TrainCostRecord(**{**rows[1].__dict__, "params_total": 1_000_000_000})
    R.write_costs(tmp_path / "cost-world" / "c.cost.parquet", rows)
    with pytest.raises(TableRefused) as e:
        check(build_table(_table7(), load_store([tmp_path])))
    _has(e.value, "mismatch", "SR-WM world / total", "cost-world", "params_total differs between repeats")


def test_validation_tables_refuse(tmp_path):
    for s in (0, 1):
        _validation(tmp_path, f"train-s{s}", s, {"rank_acc": 0.7})
    _validation(tmp_path, "train-s2", 2, {"rank_acc": 0.7}, selected_step=99)  # nothing marked selected
    spec = {"table": "4", "kind": "metrics", "title": "t4", "label_headers": ["Variant"], "seeds": [0, 1, 2],
            "columns": [{"id": "rank", "source": "validation", "metric": "rank_acc"}],
            "rows": [{"label": ["Full"], "run": ["train-s0", "train-s1", "train-s2"]}]}
    _has(_refusal(tmp_path, spec), "missing", "Full / rank", "train-s2", "0 validation rows marked selected")
    spec["rows"][0]["run"] = ["train-s0", "train-s1"]
    _has(_refusal(tmp_path, spec), "mismatch", "Full / rank", None, "training seeds [0, 1], the spec registers "
                                                                     "[0, 1, 2]")
    # two rows compared on different seed lists (each as its own row registers)
    _validation(tmp_path, "train-b-s0", 0, {"rank_acc": 0.5})
    spec["rows"] = [{"label": ["Full"], "run": ["train-s0", "train-s1"], "seeds": [0, 1]},
                    {"label": ["Ablated"], "run": ["train-b-s0"], "seeds": [0]}]
    _has(_refusal(tmp_path, spec), "mismatch", "Ablated / rank", "train-b-s0", "compared with [Full / rank]")


def test_bad_specs_are_named(tmp_path):
    with pytest.raises(SpecError, match=r"rows\[0\]\.rule: 'best' is not one of"):
        table_spec_from_dict(table1_dict(rows=[{"label": ["a", "b"], "rule": "best", "run": "x"}]))
    with pytest.raises(SpecError, match=r"rows\[0\]: names no run"):
        table_spec_from_dict(table1_dict(rows=[{"label": ["a", "b"], "rule": "selector"}]))
    (tmp_path / "t.toml").write_text('table = "1"\nkind = "success"\ntitle = "x"\n[[rows]]\nlabel = "a"\nrun = "r"\n')
    (tmp_path / "runs").mkdir()
    assert tables_main([str(tmp_path / "runs"), "--specs", str(tmp_path)]) == 2
    assert tables_main([str(tmp_path / "runs"), "--tables", "9"]) == 2


def test_table1_for_runs_refuses_naming_missing_rows(tmp_path):
    # the run registered the selector and suffix repair, but wrote only Candidate 0
    write_run(tmp_path, "eval-short", "srwm", "libero_object", {(R.CANDIDATE0, None): [1, 0, 0, 0]},
              manifest={"rules": (R.CANDIDATE0, R.SELECTOR, R.SUFFIX_REPAIR)})
    with pytest.raises(TableRefused) as e:
        table1_for_runs([tmp_path])
    for row in ("Semantic selector", "+ suffix repair"):
        _has(e.value, "missing", f"SR-WM role-conditioned FM | {row} / libero_object", "eval-short", "no rollouts with")
    md = table1_for_runs([tmp_path], partial=True)
    assert "25.0 [4.6, 69.9]" in md and md.count("MISSING [") == 2
