"""A registered run in stages: `srwm-eval run --rules candidate0 --checkpoints srwm` runs only those rollouts
(before the calibration file exists), a later `--resume` adds the rest into the same run directory and leaves
the first stage's records as they were; the run config, its hash and the manifest stay the whole run's."""

from __future__ import annotations

import pytest

from srwm.eval.parallel import evaluate
from srwm.eval.protocol import RunConfigError, load_run_config
from srwm.records import outcomes as R

pytestmark = pytest.mark.sim

RUN = """
name = "staged_test"
suite = "libero_spatial"
tasks = [0]
test_inits = [1]
seeds = [0]
calibration = "cal.json"

[[checkpoints]]
name = "srwm"
path = "random:srwm:cpu:0"

[[checkpoints]]
name = "lewm_fm"
path = "random:lewm_fm:cpu:0"

[decision]
K = 2
rules = ["candidate0", "fixed", "best_fixed", "suffix_repair"]
prefix_steps = 8

[protocol]
step_limit = 8
render_size = 64
"""


def _rollouts(out):
    return sorted(p.name for p in (out / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}"))


def test_a_staged_run_adds_its_rules_and_checkpoints_to_one_run_directory(tmp_path):
    (tmp_path / "run.toml").write_text(RUN)
    cfg, out = load_run_config(tmp_path / "run.toml"), tmp_path / "out"
    with pytest.raises(RunConfigError, match=r"stage rules \['oracle'\] are not registered"):
        evaluate(cfg, out, rules=("oracle",))
    with pytest.raises(RunConfigError, match="cal.json: calibration file not found"):
        evaluate(cfg, out)  # suffix repair reads eta from the calibration: the whole run cannot start yet

    first = evaluate(cfg, out, rules=("candidate0",), checkpoints=("srwm",))
    # registered: 2 checkpoints x (candidate0, fixed stream 1, suffix_repair) on one start; best_fixed is one of them
    assert (first["jobs"], first["registered"], first["ran"], first["rows"]) == (1, 6, 1, 1)
    (c0,) = _rollouts(out)
    assert c0 == f"srwm__test_t00_i001_s0__candidate0{R.ROLLOUTS_SUFFIX}"
    man = R.read_manifest(out / R.MANIFEST_NAME)
    assert man.run_config_sha256 == cfg.hash() and set(man.checkpoints) == {"srwm"} and man.call_budget is None
    before = (out / "rollouts" / c0).read_bytes()

    second = evaluate(cfg, out, resume=True, rules=("fixed",))  # fixed includes stream 0 = candidate0
    assert (second["jobs"], second["ran"], second["skipped"], second["rows"]) == (4, 3, 1, 4)
    assert len(_rollouts(out)) == 4 and (out / "rollouts" / c0).read_bytes() == before
    rows = R.read_rollouts(sorted((out / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}")))
    assert {(r.variant, r.rule, r.candidate_id) for r in rows} == {
        (v, rule, k) for v in ("srwm", "lewm_fm") for rule, k in (("candidate0", 0), ("fixed", 1))}
    man = R.read_manifest(out / R.MANIFEST_NAME)
    assert set(man.checkpoints) == {"srwm", "lewm_fm"}  # the earlier stage's generator stays named
    assert all(man.checkpoints[r.variant] == r.checkpoint_sha256 for r in rows)
