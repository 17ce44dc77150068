"""scripts/learning_curve.py on the committed libero_object50 runs, whose build is not in the checkout."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("learning_curve", ROOT / "scripts" / "learning_curve.py")
    lc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lc)
    return lc


def test_a_committed_run_without_its_build_needs_and_takes_the_demonstrations_count(tmp_path, monkeypatch):
    lc = _script()
    run = ROOT / "checkpoints" / "libero_object50_srwm_cpu"
    monkeypatch.chdir(tmp_path)  # the run's data path (outputs/data/...) is relative: not here
    with pytest.raises(SystemExit, match="--demos libero_object50_srwm_cpu=N"):
        lc.read_run(run)
    assert lc.main([str(run), "--demos", "libero_object50_srwm_cpu=50", "--out", str(tmp_path / "c")]) == 0
    md = (tmp_path / "c.md").read_text()
    # the closed-loop selection of the committed run: step 22,500 at 17 of 20
    assert "| libero_object50_srwm_cpu | 50 |" in md and "85% (20)" in md
    assert (tmp_path / "c.png").stat().st_size > 1000 and (tmp_path / "c.csv").read_text().count("\n") >= 2
    with pytest.raises(SystemExit):
        lc.main([str(run), "--demos", "libero_object50_srwm_cpu", "--out", str(tmp_path / "d")])


def test_records_of_an_eval_run_give_the_same_points_as_the_selection_that_ran_them(tmp_path, monkeypatch, capsys):
    """--records reads the rollouts themselves: on the committed selection's own rollouts it must give each
    checkpoint's selection.json figure, and it refuses test-init rollouts and a step measured twice."""
    lc = _script()
    run = ROOT / "checkpoints" / "libero_object50_srwm_cpu"
    monkeypatch.chdir(tmp_path)
    by_sel = {r["step"]: (r["success"], r["n"]) for r in lc.read_run(run, 50)}
    by_rec = {r["step"]: (r["success"], r["n"]) for r in
              lc.read_records(run, ROOT / "bench" / "records" / "libero_object50_select" / "srwm", 50)}
    assert by_rec == by_sel and by_rec[22500] == (0.85, 20)
    with pytest.raises(SystemExit, match="official test"):
        lc.read_records(run, ROOT / "bench" / "records" / "libero_object50_test", 50)
    with pytest.raises(SystemExit):
        lc.main([str(run), "--demos", "libero_object50_srwm_cpu=50", "--out", str(tmp_path / "c"),
                 "--records", f"{run}={ROOT / 'bench' / 'records' / 'libero_object50_select' / 'srwm'}"])
    assert "step 15000: measured twice" in capsys.readouterr().err and not (tmp_path / "c.md").exists()
