"""srwm-tables on synthetic records written through the shared schema: cells equal hand-computed values.

The fail-closed rules are in test_tables_refuse.py; both use the record builders here.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import pytest

from srwm.cli.tables import main as tables_main
from srwm.records import outcomes as R
from srwm.eval.tables import build_table, check, load_store, table1_for_runs, to_markdown, write_outputs
from srwm.eval.tables.specs import default_spec_dir, load_table_spec, table_spec_from_dict

SUITES = ("libero_object", "libero_spatial")
UNITS = [(t, i, 0) for t in (0, 1) for i in (0, 1)]  # (task, init, env seed): 4 rollouts per cell
Z95 = 1.959963984540054


def wilson_by_hand(k: int, n: int) -> tuple[float, float]:
    p = k / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / (1 + Z95**2 / n)
    return 100 * (centre - half), 100 * (centre + half)


def rollouts(run, variant, suite, rule, outcomes, *, K=4, candidate_id=None, units=UNITS, **kw):
    """One rollout record per unit with the given outcomes (1/0)."""
    base = dict(checkpoint_sha256=f"{variant}-sha", step_limit=280, call_budget=8, replans=10,
                generation_calls=40, hardware="cpu:test", threshold_selection_split="val")
    if rule == R.BEST_FIXED:
        base["fixed_id_selection_split"] = "val"
    base.update(kw)
    return [R.RolloutRecord(run_id=run, variant=variant, rule=rule, K=K, candidate_id=candidate_id, suite=suite,
                            task_index=t, task_name=f"task{t}", init_index=i, env_seed=e, success=bool(y),
                            steps=100, candidate_noise_seeds=tuple(range(100 * i + 10 * t, 100 * i + 10 * t + K)),
                            **base)
            for (t, i, e), y in zip(units, outcomes)]


def write_run(root: Path, run: str, variant: str, suite: str, streams: dict, *, K=4, units=UNITS,
              manifest: dict | None = None, **kw) -> Path:
    """A run dir: ``streams`` maps (rule, candidate_id) -> outcomes; plus its run manifest."""
    recs = []
    for (rule, cid), outcomes in streams.items():
        recs += rollouts(run, variant, suite, rule, outcomes, K=K, candidate_id=cid, units=units, **kw)
    d = root / run
    R.write_rollouts(d / "records" / "shard0.rollouts.parquet", recs)
    tasks = sorted({u[0] for u in units})
    m = dict(run_id=run, kind="eval", run_config_path=f"data_manifests/runs/{run}.toml", run_config_sha256="f" * 64,
             run_config={"suite": suite}, checkpoints={variant: f"{variant}-sha"}, suite=suite, tasks=tuple(tasks),
             init_indices={str(t): sorted({u[1] for u in units if u[0] == t}) for t in tasks},
             env_seeds=tuple(sorted({u[2] for u in units})), rules=tuple(dict.fromkeys(r for r, _ in streams)),
             K=(K,), call_budget=8)
    m.update(manifest or {})
    R.write_manifest(d, R.RunManifest(**m))
    return d


# per suite: SR-WM streams (hand-picked so every cell is known)
SRWM = {
    "libero_object": {(R.CANDIDATE0, None): [1, 0, 0, 0], (R.RANDOM, None): [0, 1, 0, 0],
                      (R.SELECTOR, None): [1, 1, 0, 1], (R.FULL_RESAMPLING, None): [1, 1, 0, 0],
                      (R.SUFFIX_REPAIR, None): [1, 1, 1, 1], (R.FIXED, 0): [1, 0, 0, 0], (R.FIXED, 1): [0, 1, 0, 0],
                      (R.FIXED, 2): [0, 0, 0, 0], (R.FIXED, 3): [0, 0, 1, 0]},
    "libero_spatial": {(R.CANDIDATE0, None): [0, 0, 0, 0], (R.RANDOM, None): [0, 0, 0, 1],
                       (R.SELECTOR, None): [1, 0, 0, 0], (R.FULL_RESAMPLING, None): [1, 0, 0, 0],
                       (R.SUFFIX_REPAIR, None): [1, 1, 0, 0], (R.FIXED, 0): [0, 0, 0, 0], (R.FIXED, 1): [0, 0, 0, 0],
                       (R.FIXED, 2): [0, 1, 0, 0], (R.FIXED, 3): [0, 0, 0, 0]},
}
LEWM = {"libero_object": {(R.CANDIDATE0, None): [0, 0, 0, 1]}, "libero_spatial": {(R.CANDIDATE0, None): [0, 0, 0, 0]}}
SHORT = {"libero_object": "obj", "libero_spatial": "spa"}


def table1_dict(**over) -> dict:
    rows = [("LeWM latent + FM", "Candidate 0", "lewm_fm", R.CANDIDATE0, 0)]
    rows += [("SR-WM", lab, "srwm", rule, 1) for lab, rule in (
        ("Candidate 0", R.CANDIDATE0), ("Random@4", R.RANDOM), ("Semantic selector", R.SELECTOR),
        ("+ full resampling", R.FULL_RESAMPLING), ("+ suffix repair", R.SUFFIX_REPAIR))]
    rows += [("SR-WM", "Oracle@4", "srwm", "oracle", 2)]
    d = {"table": "1", "kind": "success", "title": "Rollout success", "label_headers": ["Generator", "Rule"],
         "K": 4, "seeds": [0], "average": True, "tasks": {s: [0, 1] for s in SUITES},
         "inits": {s: [0, 1] for s in SUITES},
         "columns": [{"id": s, "label": s, "suite": s} for s in SUITES],
         "rows": [{"label": [g, lab], "variant": v, "rule": rule, "group": grp,
                   "runs": {s: f"eval-{v}-{SHORT[s]}" for s in SUITES}} for g, lab, v, rule, grp in rows],
         "comparisons": [{"a": "SR-WM | Semantic selector", "b": "SR-WM | Candidate 0"}],
         "ladder": ["SR-WM | Candidate 0", "SR-WM | Semantic selector", "SR-WM | + suffix repair"]}
    d.update(over)
    return d


@pytest.fixture
def runs(tmp_path) -> Path:
    root = tmp_path / "runs"
    for s in SUITES:
        write_run(root, f"eval-srwm-{SHORT[s]}", "srwm", s, SRWM[s])
        write_run(root, f"eval-lewm_fm-{SHORT[s]}", "lewm_fm", s, LEWM[s])
    return root


def test_table1_cells_equal_hand_computed_values(runs, tmp_path):
    table = check(build_table(table_spec_from_dict(table1_dict()), load_store([runs])))
    expect = {  # successes of 4 per suite
        "SR-WM | Candidate 0": (1, 0), "SR-WM | Random@4": (1, 1), "SR-WM | Semantic selector": (3, 1),
        "SR-WM | + full resampling": (2, 1), "SR-WM | + suffix repair": (4, 2),
        "SR-WM | Oracle@4": (3, 1),  # object: streams cover units 0,1,3; spatial: stream 2 covers unit 1
        "LeWM latent + FM | Candidate 0": (1, 0)}
    for row, ks in expect.items():
        for suite, k in zip(SUITES, ks):
            cell = table.cells[(row, suite)]
            lo, hi = wilson_by_hand(k, 4)
            assert cell.value == pytest.approx(25.0 * k)
            assert (cell.extra["lo"], cell.extra["hi"]) == (pytest.approx(lo), pytest.approx(hi))
            assert cell.counts == {"tasks": 2, "inits": 4, "seeds": 1, "rollouts": 4}
        assert table.cells[(row, "average")].value == pytest.approx(25.0 * sum(ks) / 2)
    # paired: selector vs candidate 0 on object: +50 pp, discordant 2 vs 0 -> exact McNemar p = 2 * 0.5**2
    comp = {c.a: c.result for c in table.comparisons}
    obj = comp["SR-WM | Semantic selector / libero_object"]
    assert (obj.diff_pp, obj.n10, obj.n01, obj.n_groups) == (50.0, 2, 0, 4)
    assert obj.p_mcnemar == pytest.approx(0.5)
    assert obj.lo <= 50.0 <= obj.hi and 0.0 <= obj.lo and obj.hi <= 100.0
    spa = comp["SR-WM | Semantic selector / libero_spatial"]
    assert (spa.diff_pp, spa.n10, spa.n01, spa.p_mcnemar) == (25.0, 1, 0, 1.0)


def test_cell_map_is_complete_and_files_written(runs, tmp_path):
    table = check(build_table(table_spec_from_dict(table1_dict()), load_store([runs])))
    paths = write_outputs(table, tmp_path / "out")
    assert sorted(p.name for p in paths) == ["table1.cells.json", "table1.csv", "table1.md", "table1.tex",
                                             "table1_bars.png", "table1_ladder.png"]
    trace = json.loads((tmp_path / "out" / "table1.cells.json").read_text())
    assert len(trace["cells"]) == 7 * 3  # 7 rows x (2 suites + average)
    for cid, c in trace["cells"].items():
        assert c["runs"] and c["checkpoints"] and c["record_files"], cid
        assert all(Path(f).is_file() for f in c["record_files"])
        assert not c["problems"]
        if c["column"] == "average":
            assert c["derived_from"] == [f"{c['row']} / {s}" for s in SUITES]
    assert trace["cells"]["SR-WM | Oracle@4 / libero_object"]["runs"] == ["eval-srwm-obj"]
    assert trace["cells"]["LeWM latent + FM | Candidate 0 / libero_spatial"]["checkpoints"] == ["lewm_fm-sha"]
    rows = list(csv.DictReader(io.StringIO((tmp_path / "out" / "table1.csv").read_text())))
    assert len(rows) == 21 and {r["column"] for r in rows} == {*SUITES, "Average"}
    assert float(next(r for r in rows if r["row"] == "SR-WM | + suffix repair" and r["column"] == SUITES[0])
                 ["value"]) == 100.0


def test_markdown_latex_and_png_render(runs, tmp_path):
    from matplotlib.image import imread
    from pylatexenc.latexwalker import LatexEnvironmentNode, LatexMacroNode, LatexWalker

    table = check(build_table(table_spec_from_dict(table1_dict()), load_store([runs])))
    write_outputs(table, tmp_path)
    md = (tmp_path / "table1.md").read_text().splitlines()
    grid = [ln for ln in md if ln.startswith("|")]
    assert len(grid) == 2 + 7 and len({len(ln) for ln in grid}) == 1  # aligned for a terminal
    assert "| SR-WM" in grid[-1] and "75.0 [30.1, 95.4]" in grid[-1]
    assert any("95% Wilson interval" in ln and "4 rollouts per cell" in ln for ln in md)
    tex = (tmp_path / "table1.tex").read_text()
    nodes, _, _ = LatexWalker(tex).get_latex_nodes()
    env = next(n for n in nodes if isinstance(n, LatexEnvironmentNode))
    assert env.environmentname == "table"
    tab = next(n for n in env.nodelist if isinstance(n, LatexEnvironmentNode) and n.environmentname == "tabular")
    macros = [n.macroname for n in tab.nodelist if isinstance(n, LatexMacroNode)]
    assert macros.count("toprule") == 1 and macros.count("bottomrule") == 1 and macros.count("midrule") == 3
    assert tab.latex_verbatim().count(r"\\") == 1 + 7
    assert tab.nodeargd.argnlist[-1].latex_verbatim() == "{llccc}"
    for png in ("table1_bars.png", "table1_ladder.png"):
        img = imread(tmp_path / png)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_table1_for_runs_from_registered_config(runs):
    md = table1_for_runs([runs])
    lines = [ln for ln in md.splitlines() if ln.startswith("| SR-WM")]
    assert [ln.split("|")[2].strip() for ln in lines] == [
        "Candidate 0", "Random@4", "Semantic selector", "+ full resampling", "+ suffix repair", "Oracle@4"]
    sel = next(ln for ln in lines if "Semantic selector" in ln)
    assert "75.0 [30.1, 95.4]" in sel and sel.rstrip(" |").endswith("50.0")
    lewm = next(ln for ln in md.splitlines() if ln.startswith("| LeWM"))
    assert "Candidate 0" in lewm and "25.0" in lewm


def _validation(root: Path, run: str, seed: int, values: dict, *, selected_step=20, variant="srwm", **kw):
    rows = [R.ValidationRecord(run_id=run, variant=variant, seed=seed, step=step, epoch=step // 10,
                               selected=step == selected_step, n_pairs=10,
                               **{k: (v if step == selected_step else 0.0) for k, v in values.items()}, **kw)
            for step in (10, 20, 30)]
    R.write_validation(root / run / "val.validation.parquet", rows)


def test_table4_mean_std_over_seeds(tmp_path):
    vals = {0: (0.10, 0.20, 0.70), 1: (0.20, 0.10, 0.80), 2: (0.30, 0.30, 0.90)}
    for s, (re, gap, acc) in vals.items():
        _validation(tmp_path, f"train-full-s{s}", s, {"role_error": re, "shuffle_gap": gap, "rank_acc": acc})
    spec = load_table_spec(default_spec_dir() / "table4.toml")
    spec = table_spec_from_dict({"table": "4", "kind": "metrics", "title": "t4", "label_headers": ["Variant"],
                                 "seeds": [0, 1, 2], "columns": [
                                     {"id": c.id, "label": c.label, "source": c.source, "metric": c.metric,
                                      "fmt": c.fmt, "scale": c.scale} for c in spec.columns],
                                 "rows": [{"label": ["Full"], "run": [f"train-full-s{s}" for s in vals]}]})
    table = check(build_table(spec, load_store([tmp_path])))
    re, gap, acc = (table.cells[("Full", c)] for c in ("role_error", "shuffle_gap", "rank_acc"))
    assert re.value == pytest.approx(0.2) and re.extra["std"] == pytest.approx(0.1)  # sample std, ddof 1
    assert re.text == "0.200 ± 0.100" and gap.text == "0.200 ± 0.100"
    assert acc.value == pytest.approx(80.0) and acc.text == "80.0 ± 10.0"
    assert set(re.runs) == {"train-full-s0", "train-full-s1", "train-full-s2"} and len(re.files) == 3


def test_table3_probe_metrics_and_rollout_sr(runs, tmp_path):
    for s, b in enumerate((0.8, 0.9, 1.0)):
        _validation(runs, f"train-srwm-s{s}", s, {"binding_acc": b, "relation_auroc": 0.5, "phase_macro_f1": 0.6})
    spec = table_spec_from_dict({
        "table": "3", "kind": "metrics", "title": "t3", "label_headers": ["Representation"], "rule": "selector",
        "K": 4, "seeds": [0], "tasks": {s: [0, 1] for s in SUITES}, "inits": {s: [0, 1] for s in SUITES},
        "columns": [{"id": "bind", "source": "validation", "metric": "binding_acc", "scale": 100.0,
                     "seeds": [0, 1, 2]},
                    {"id": "sr", "source": "rollouts", "metric": "success", "suite": list(SUITES)}],
        "rows": [{"label": ["SR-WM"], "variant": "srwm",
                  "runs": {"validation": [f"train-srwm-s{s}" for s in range(3)],
                           "rollouts": ["eval-srwm-obj", "eval-srwm-spa"]}}]})
    table = check(build_table(spec, load_store([runs])))
    assert table.cells[("SR-WM", "bind")].text == "90.0 ± 10.0"
    sr = table.cells[("SR-WM", "sr")]
    assert sr.value == pytest.approx(50.0) and sr.counts["rollouts"] == 8  # 4 of 8 pooled over both suites


def test_table6_regimes_compared_along_rows(tmp_path):
    for regime, ys in (("zero", [0, 0, 0, 1]), ("adapted", [1, 1, 1, 0]), ("scratch", [1, 0, 0, 0])):
        write_run(tmp_path, f"eval-{regime}", "srwm", "libero_goal", {(R.SUFFIX_REPAIR, None): ys})
    spec = table_spec_from_dict({
        "table": "6", "kind": "success", "title": "t6", "label_headers": ["Train -> Test"], "variant": "srwm",
        "rule": "suffix_repair", "K": 4, "compare": "row", "seeds": [0], "tasks": {"libero_goal": [0, 1]},
        "inits": {"libero_goal": [0, 1]},
        "columns": [{"id": "zero_shot"}, {"id": "adapted"}, {"id": "scratch"}],
        "rows": [{"label": ["Object → Goal"], "suite": "libero_goal",
                  "runs": {"zero_shot": "eval-zero", "adapted": "eval-adapted", "scratch": "eval-scratch"}}],
        "comparisons": [{"axis": "columns", "a": "adapted", "b": "scratch"}]})
    table = check(build_table(spec, load_store([tmp_path])))
    assert [table.cells[("Object → Goal", c)].value for c in ("zero_shot", "adapted", "scratch")] == [25, 75, 25]
    (comp,) = table.comparisons
    assert (comp.result.diff_pp, comp.result.n10, comp.result.n01) == (50.0, 2, 0)


def _costs(root, run, variant, n=3, hardware="H100", **kw):
    rows = [R.TrainCostRecord(run_id=run, variant=variant, repeat=i, params_total=45_400_000,
                              params_trainable=45_000_000, hardware=hardware, peak_train_memory_gb=9.0 + i,
                              generation_ms=None if variant == "world" else 30.0 + 2 * i, scoring_ms=7.0,
                              checkpoint_sha256=f"{variant}-sha", **kw)
            for i in range(n)]
    R.write_costs(root / run / "c.cost.parquet", rows)


def _table7(**over):
    d = {"table": "7", "kind": "cost", "title": "t7", "label_headers": ["Model"], "repeats": 3,
         "columns": [{"id": "total", "metric": "params_total", "scale": 1e-6, "fmt": "{:.1f}M"},
                     {"id": "memory", "metric": "peak_train_memory_gb"},
                     {"id": "gen", "metric": "generation_ms"}, {"id": "score", "metric": "scoring_ms"}],
         "rows": [{"label": ["SR-WM + FM"], "variant": "srwm", "run": "cost-srwm"},
                  {"label": ["SR-WM world"], "variant": "world", "run": "cost-world"}]}
    d.update(over)
    return table_spec_from_dict(d)


def test_table7_costs(tmp_path):
    _costs(tmp_path, "cost-srwm", "srwm")
    _costs(tmp_path, "cost-world", "world")
    table = check(build_table(_table7(), load_store([tmp_path])))
    c = {k[1]: v for k, v in table.cells.items() if k[0] == "SR-WM + FM"}
    assert c["total"].text == "45.4M" and c["memory"].text == "10.0 ± 1.0" and c["gen"].text == "32.0 ± 2.0"
    assert c["score"].text == "7.0 ± 0.0"
    assert table.cells[("SR-WM world", "gen")].text == "n/a"
    assert c["total"].checkpoints == ("srwm-sha",) and c["total"].runs == ("cost-srwm",)
    assert "Mean ± sample std over 3 repetitions" in to_markdown(table) and "H100 (fp32)" in to_markdown(table)


def test_ksweep_regret_and_oracle(tmp_path):
    # K=8 fixed streams: stream k succeeds on unit k only (k < 4); selector at K=1, 2 given per unit
    streams = {(R.FIXED, k): [int(u == k) for u in range(4)] for k in range(8)}
    write_run(tmp_path, "sweep8", "srwm", "libero_object", streams, K=8)
    for K, ys in ((1, [1, 0, 0, 0]), (2, [1, 0, 0, 0])):
        write_run(tmp_path, f"sweep{K}", "srwm", "libero_object", {(R.SELECTOR, None): ys}, K=K,
                  effective_candidates=float(K) - 0.5)
    spec = table_spec_from_dict({
        "table": "k-sweep", "kind": "ksweep", "title": "sweep", "label_headers": ["K"], "variant": "srwm",
        "rule": "selector", "oracle_K": 8, "suite": "libero_object", "seeds": [0],
        "tasks": {"libero_object": [0, 1]}, "inits": {"libero_object": [0, 1]},
        "rows": [{"label": [f"K={K}"], "K": K, "runs": {"selected": f"sweep{K}", "oracle": "sweep8"}}
                 for K in (1, 2)]})
    table = check(build_table(spec, load_store([tmp_path])))
    assert table.cells[("K=1", "oracle")].value == 25.0 and table.cells[("K=2", "oracle")].value == 50.0
    assert table.cells[("K=1", "regret")].value == 0.0 and table.cells[("K=2", "regret")].value == 25.0
    assert table.cells[("K=2", "effective")].value == pytest.approx(1.5)
    paths = write_outputs(table, tmp_path / "out", formats=["md"])
    assert [p.name for p in paths][-1] == "tablek-sweep_ksweep.png"


def test_registered_paper_specs_load_and_refuse_without_runs(tmp_path, capsys):
    ids = sorted(load_table_spec(p).table for p in default_spec_dir().glob("*.toml"))
    assert ids == ["1", "3", "4", "5", "6", "7", "k-sweep"]
    (tmp_path / "runs").mkdir()
    rc = tables_main([str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "out").exists()
    assert ("table 1, cell [SR-WM role-conditioned FM | + suffix repair / libero_10], run 'eval-srwm-libero10': "
            "missing: no records of this run") in err
    for t in ids:
        assert f"table {t} refused" in err


def test_table1_from_runs_compares_generators_paired_and_newcombe(runs):
    from srwm.eval.tables import table1_spec_from_manifests
    from srwm.eval.tables.stats import newcombe_paired, wilson

    store = load_store([runs])
    table = build_table(table1_spec_from_manifests(store.manifests.values()), store)
    cross = {(c.a, c.b, c.col): c.result for c in table.comparisons if "LeWM" in c.b}
    key = "{} | Candidate 0 / {}"
    obj = cross[(key.format("SR-WM role-conditioned FM", "libero_object"),
                 key.format("LeWM latent + FM", "libero_object"), "libero_object")]
    # SR-WM C0 [1, 0, 0, 0] vs LeWM C0 [0, 0, 0, 1] on the same units: one discordant pair each way
    assert (obj.diff_pp, obj.n10, obj.n01, obj.p_mcnemar) == (0.0, 1, 1, 1.0)
    assert obj.w_lo < 0.0 < obj.w_hi
    # within a generator, on the same units: suffix repair against Candidate 0 and Random@4, Oracle@4 against C0
    within = {(c.a, c.b): c.result for c in table.comparisons if c.col == "libero_object"}
    sr = "SR-WM role-conditioned FM | {} / libero_object"
    rep = within[(sr.format("+ suffix repair"), sr.format("Candidate 0"))]
    assert (rep.diff_pp, rep.n10, rep.n01) == (75.0, 3, 0)  # repair 4 of 4, C0 unit 0 only
    assert (sr.format("+ suffix repair"), sr.format("Random@4")) in within
    orc = within[(sr.format("Oracle@4"), sr.format("Candidate 0"))]
    assert (orc.diff_pp, orc.n10, orc.n01) == (50.0, 2, 0)  # streams cover units 0, 1, 3
    spa = cross[(key.format("SR-WM role-conditioned FM", "libero_spatial"),
                 key.format("LeWM latent + FM", "libero_spatial"), "libero_spatial")]
    # all-zero on both sides: the bootstrap collapses to 0, Newcombe's interval is +- the Wilson upper bound
    assert (spa.lo, spa.hi) == (0.0, 0.0)
    assert spa.w_hi == pytest.approx(wilson(0, 4).hi) and spa.w_lo == pytest.approx(-wilson(0, 4).hi)
    lo, hi = newcombe_paired(12, 9, 2, 21)  # Newcombe (1998) paired example: 44 pairs, difference +15.9 pp
    assert lo < 100 * 7 / 44 < hi and lo > 0.0 and hi < 30.0
    with pytest.raises(ValueError):
        newcombe_paired(0, 0, 0, 0)
