"""Decision rules, call accounting, calibration refusal and run-config parsing on hand-made values (no simulator)."""

import json
from pathlib import Path

import numpy as np
import pytest

from srwm.records import outcomes as R
from srwm.eval.diagnostics import effective_count
from srwm.eval.protocol import RunConfigError, load_calibration, load_run_config
from srwm.eval.rules import (Candidate, Rule, best_fixed_from_validation, decide, eta_from_validation,
                             expand_rules, first_pass, noise_seed, oracle_at_k, rule_eta)

J = 4


def cands(scores, viols):
    return [Candidate(("first", i), s, v, f"k{i}") for i, (s, v) in enumerate(zip(scores, viols))]


class Regen:
    """A scripted generator: returns the given (score, violation) per call and logs the calls."""

    def __init__(self, outcomes):
        self.outcomes, self.calls = list(outcomes), []

    def __call__(self, kind, anchor, jstar, i):
        self.calls.append((kind, anchor.origin, jstar, i))
        s, v = self.outcomes[i]
        return Candidate((kind, i), s, v, ("resample" if kind == "full" else "repair") + str(i))


def test_fixed_random_and_selector_choose_without_extra_calls():
    first = cands([0.1, 0.9, 0.5], [J, 1, J])
    d = decide(Rule("fixed", 2), first[2:], J, 0.0, 5)
    assert d.chosen.origin == "k2" and d.calls == 1 and d.accepted
    d = decide(Rule("selector"), first, J, 0.0, 5)
    assert d.chosen.origin == "k1" and d.calls == 3 and not d.repaired
    assert not d.accepted  # argmax predicts a violation; plain selector still executes it
    rng = np.random.default_rng(0)
    picks = {first_pass(Rule("random"), 4, rng)[0] for _ in range(200)}
    assert picks == {0, 1, 2, 3}
    assert first_pass(Rule("candidate0", 0), 4, rng) == [0]
    assert first_pass(Rule("selector"), 4, rng) == [0, 1, 2, 3]


def test_repair_pins_prefix_before_earliest_violation_and_counts_calls():
    first = cands([0.1, 0.9, 0.5], [J, 2, J])
    regen = Regen([(0.8, 3), (0.7, J)])
    d = decide(Rule("suffix_repair"), first, J, 0.0, 6, regen)
    assert regen.calls[0] == ("suffix", "k1", 2, 0)  # anchored on k* at its j*
    assert regen.calls[1] == ("suffix", "repair0", 3, 1)  # then on the repaired chunk's own j*
    assert d.chosen.origin == "repair1" and d.accepted and d.repaired and d.calls == 5


def test_low_score_alone_repairs_the_whole_chunk_and_resampling_discards_it():
    first = cands([-1.0, -2.0], [J, J])
    regen = Regen([(0.5, J)])
    d = decide(Rule("suffix_repair"), first, J, 0.0, 4, regen)
    assert regen.calls == [("suffix", "k0", 0, 0)] and d.accepted
    regen = Regen([(0.5, J)])
    d = decide(Rule("full_resampling"), first, J, 0.0, 4, regen)
    assert regen.calls == [("full", "k0", 0, 0)] and d.chosen.origin == "resample0"


@pytest.mark.parametrize("rule", ["full_resampling", "suffix_repair"])
def test_budget_is_shared_and_exhaustion_goes_to_fallback(rule):
    first = cands([0.9, 0.1], [0, J])
    regen = Regen([(0.9, 1)] * 10)
    d = decide(Rule(rule), first, J, 0.0, 5, regen)
    assert len(regen.calls) == 3 and d.calls == 5  # K = 2 first-pass + 3 extra = budget 5
    assert d.chosen is None and d.fallback and not d.accepted
    # an accepted first pass spends nothing extra
    regen = Regen([])
    d = decide(Rule(rule), cands([0.9, 0.1], [J, 0]), J, 0.0, 5, regen)
    assert d.calls == 2 and d.chosen.origin == "k0" and regen.calls == []


def test_expand_rules_and_best_fixed_is_a_row_of_its_stream():
    run, der = expand_rules(["candidate0", "fixed", "best_fixed", "random", "selector"], 4, 2)
    assert [(r.name, r.stream) for r in run] == [("candidate0", 0), ("fixed", 1), ("fixed", 2), ("fixed", 3),
                                                  ("random", None), ("selector", None)]
    assert der["best_fixed"] == Rule("fixed", 2)
    run, der = expand_rules(["best_fixed"], 4, 3)
    assert [(r.name, r.stream) for r in run] == [("candidate0", 0), ("fixed", 3)]
    with pytest.raises(ValueError):
        expand_rules(["best_fixed"], 4, None)


def _row(rule, k, init, success):
    return R.RolloutRecord(run_id="r", checkpoint_sha256="x", variant="srwm", rule=rule, K=2, suite="libero_object",
                           task_index=0, task_name="t", init_index=init, env_seed=0, success=success, steps=5,
                           step_limit=10, generation_calls=1, call_budget=2, replans=1, candidate_id=k)


def test_oracle_is_max_over_fixed_streams_per_init():
    rows = [_row("candidate0", 0, 0, False), _row("fixed", 1, 0, True), _row("candidate0", 0, 1, False),
            _row("fixed", 1, 1, False), _row("selector", None, 1, True)]
    o = oracle_at_k(rows, 2)
    assert o == {("srwm", 0, 0, 0): 1, ("srwm", 0, 1, 0): 0}  # the selector's success is not oracle coverage
    with pytest.raises(ValueError, match="missing"):
        oracle_at_k(rows[:1], 2)


def test_calibration_choices_and_seeds():
    k, rates = best_fixed_from_validation({0: [0, 1], 1: [1, 1], 2: [1, 1]})
    assert k == 1 and rates == [0.5, 1.0, 1.0]
    assert eta_from_validation([0.0, 1.0, 2.0, 3.0, 4.0], 0.25) == pytest.approx(1.0)
    s = {noise_seed(0, t, i, 0, r, k) for t in range(2) for i in range(3) for r in range(4) for k in range(4)}
    assert len(s) == 96 and noise_seed(0, 1, 2, 0, 3, 1) == noise_seed(0, 1, 2, 0, 3, 1)


def test_effective_count_collapses_near_duplicates():
    a = np.zeros((4, 16, 7))
    a[1] += 0.001
    a[2] += 1.0
    a[3] -= 1.0
    stats = {"mean": [0.0] * 7, "std": [0.5] * 7}
    assert effective_count(a, stats, 0.05) == 3
    assert effective_count(a, stats, 10.0) == 1


def _cal(tmp_path, **over):
    d = dict(run="r", split="val", placement="sampled", suite="libero_object", tasks=[0], placement_seeds=[5],
             min_distance_to_official=0.03, K=2,
             generators={"srwm": dict(best_fixed_id=1, eta=0.1, max_generation_calls=4, checkpoint_sha256="ab")})
    d.update(over)
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(d))
    return p


def test_calibration_on_test_inits_is_refused(tmp_path):
    assert load_calibration(_cal(tmp_path)).generators["srwm"].best_fixed_id == 1
    with pytest.raises(RunConfigError, match="sampled"):
        load_calibration(_cal(tmp_path, placement="official"))
    with pytest.raises(RunConfigError, match="split='test'"):
        load_calibration(_cal(tmp_path, split="test"))
    with pytest.raises(RunConfigError, match="coincides"):
        load_calibration(_cal(tmp_path, min_distance_to_official=0.0))


def test_run_configs_parse_and_bad_keys_name_the_file(tmp_path):
    root = Path(__file__).resolve().parents[1] / "data_manifests" / "runs"
    cfg = load_run_config(root / "libero_object_cpu.toml")
    assert cfg.step_limit == 280 and len(cfg.tasks) == 10 and cfg.test_inits == (0, 1, 2, 3, 4)
    assert "LeRobot" in cfg.protocol_note()
    bad = tmp_path / "bad.toml"
    bad.write_text((root / "smoke_random.toml").read_text().replace("prefix_steps = 8", "prefix_step = 8"))
    with pytest.raises(RunConfigError, match=r"bad.toml: unknown key 'prefix_step'"):
        load_run_config(bad)
    bad.write_text((root / "smoke_random.toml").read_text().replace('calibration = "outputs/eval/smoke_random.calibration.json"\n', ""))
    with pytest.raises(RunConfigError, match="need a calibration file"):
        load_run_config(bad)


def test_safety_layer_clips_counts_and_never_bypasses():
    from srwm.eval.safety import SafetyLayer

    s = SafetyLayer(-np.ones(7), np.ones(7))
    a = np.zeros((3, 7))
    a[0, 0], a[1, 6] = 1.5, -2.0
    out = s.filter(a, 8)
    assert out.max() <= 1 and out.min() >= -1 and s.clips == 2 and s.events[0].kind == "clip"
    s.executed(np.r_[np.zeros(6), 1.0])
    stop = s.on_rejected(16, 4, prior=None)
    assert stop.shape == (4, 7) and not stop[:, :6].any() and (stop[:, 6] == 1.0).all()  # hold, keep the grasp
    assert s.fallbacks == 1 and s.safe_stops == 1
    bad = np.full((2, 7), np.nan)
    assert np.isfinite(s.filter(bad, 20)).all() and s.events[-1].kind == "nonfinite"
    prior = np.full((8, 7), 3.0)
    p = SafetyLayer(-np.ones(7), np.ones(7), fallback="prior")
    assert (p.on_rejected(0, 4, prior) == 1.0).all() and p.clips == 28  # the prior is clipped too
    g = SafetyLayer(-np.ones(7), np.ones(7), gripper="sign")
    assert list(g.filter(np.c_[np.zeros((3, 6)), [-0.3, 0.0, 0.7]], 0)[:, 6]) == [-1.0, 1.0, 1.0]
    # hysteresis: closes only above +0.5, opens only below -0.5, in between keeps the hand's state
    h = SafetyLayer(-np.ones(7), np.ones(7), gripper="hysteresis", gripper_threshold=0.5)
    cmd = [-0.3, 0.4, 0.6, 0.1, -0.4, 0.2, -0.7, 0.3]
    out = h.filter(np.c_[np.zeros((8, 6)), cmd], 0)[:, 6]
    assert list(out) == [-1.0, -1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0]
    h.executed(np.r_[np.zeros(6), 1.0])  # a chunk starts from the state its predecessor left the hand in
    assert list(h.filter(np.c_[np.zeros((2, 6)), [0.0, -0.2]], 8)[:, 6]) == [1.0, 1.0]


def test_sampled_placement_runs_plan_train_rows_and_refuse_mixes(tmp_path):
    from srwm.eval.runner import plan_jobs

    root = Path(__file__).resolve().parents[1] / "data_manifests" / "runs"
    cfg = load_run_config(root / "libero_object_cpu_c0_train.toml")
    jobs, _ = plan_jobs(cfg, None)
    assert {(j.init_kind, j.split) for j in jobs} == {("sampled", "train")}
    assert sorted({j.init for j in jobs}) == [0, 1, 2, 3, 4] and len(jobs) == 10 * 5 * 3
    assert "__train_t00_i000_s0__" in jobs[0].key
    official = load_run_config(root / "libero_object_cpu_c0.toml")
    assert "placement" not in official.to_dict()  # official configs hash as before the option existed
    assert {(j.init_kind, j.split) for j in plan_jobs(official, None)[0]} == {("official", "test")}
    text = (root / "libero_object_cpu_c0_train.toml").read_text()
    for old, new, msg in (('placement_split = "train"', 'placement_split = "test"', "never 'test'"),
                          ("seeds = [0]\n", "seeds = [0]\ntest_inits = [0]\n", "test_inits must be empty"),
                          ('placement = "sampled"\n', "", "need placement = 'sampled'"),
                          ("placement_seeds = [0, 1, 2, 3, 4]", "placement_seeds = []", "placement_seeds and seeds")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new, 1))
        with pytest.raises(RunConfigError, match=msg):
            load_run_config(bad)


def test_graded_outcome_and_summary_from_true_labels():
    from types import SimpleNamespace

    from srwm.eval.labels_after import graded_outcome, graded_summary

    T, L = 6, 4
    z = np.zeros((T, L), bool)
    contact, grasp = z.copy(), z.copy()
    contact[2:, 0] = True
    contact[:, 1] = True  # a leaf beyond n_leaves: ignored
    grasp[4, 0] = True
    mask = np.ones((T, L), bool)
    phase = np.array([0, 0, 1, 2, 6, 7])  # approach, grasp, transport, interact, transition
    labels = SimpleNamespace(contact_leaf=contact, contact_leaf_mask=mask, grasp_leaf=grasp,
                             grasp_leaf_mask=mask & (np.arange(T) != 4)[:, None], establish=z, establish_mask=mask,
                             phase=phase, phase_mask=np.array([1, 1, 1, 0, 1, 1], bool))
    tp = np.zeros((T, L, 3))
    tp[:, 0] = [0.1, 0.0, 0.8]
    tp[5, 0, 2] = 0.85
    sig = SimpleNamespace(target_pos=tp, eef_pos=np.tile([0.1, 0.0, 0.9], (T, 1)))
    g = graded_outcome(labels, 1, sig)
    # the grasp step is masked, transport's step is unlabeled: contact only, furthest labeled phase "grasp"
    assert (g.contact, g.grasp, g.established, g.furthest_phase) == (True, False, False, "grasp")
    assert g.min_eef_target_cm == pytest.approx(5.0) and g.max_lift_cm == pytest.approx(5.0)
    runs = {"srwm__test_t00_i000_s0__selector": g.as_dict() | {"success": False},
            "srwm__test_t00_i001_s0__selector": graded_outcome(labels, 0, None).as_dict() | {"success": True}}
    s = graded_summary(runs)["srwm / selector"]
    assert (s["n"], s["success"], s["contact"], s["grasp"]) == (2, 1, 1, 0)
    assert s["furthest_phase"] == {"grasp": 2} and s["min_eef_target_cm"] == pytest.approx(5.0)


def test_label_resume_reuses_stored_truths_without_the_simulator(tmp_path):
    from srwm.eval.labels_after import ReplanTruth, label_run, precision_recall

    logs = tmp_path / "logs"
    logs.mkdir()
    keys = ["srwm__test_t00_i000_s0__selector", "srwm__test_t00_i001_s0__selector"]
    truths = {keys[0]: [ReplanTruth(0, 2, True, True, True, False), ReplanTruth(8, 2, True, False, False, False)],
              keys[1]: [ReplanTruth(0, 2, False, True, False, False)]}
    entries = {}
    for k in keys:
        (logs / f"{k}.npz").write_bytes(b"never read: its labels are stored")
        entries[k] = (precision_recall(truths[k]) | {"success": False, "contact": True, "grasp": False,
                      "established": False, "furthest_phase": "grasp", "min_eef_target_cm": 3.0, "max_lift_cm": 0.0,
                      "truths": [list(t.__dict__.values()) for t in truths[k]]})
    (logs / f"{keys[0]}.npz.tmp.npz").write_bytes(b"a log still being written: skipped")
    (tmp_path / "ground_truth.json").write_text(json.dumps({"summary": {}, "rollouts": entries}))
    s = label_run(tmp_path, plots=0, resume=True)
    assert (s["replans"], s["true_violations"], s["predicted_violations"]) == (3, 2, 2)
    assert s["violation_precision"] == 0.5 and s["violation_recall"] == 0.5 and s["rollouts"] == 2
    assert s["graded"]["srwm / selector"]["contact"] == 2
    saved = json.loads((tmp_path / "ground_truth.json").read_text())
    assert set(saved["rollouts"]) == set(keys) and saved["summary"]["replans"] == 3
    (tmp_path / "ground_truth.json").write_text("{broken")
    with pytest.raises(ValueError, match="ground_truth.json: not a ground-truth file"):
        label_run(tmp_path, plots=0, resume=True)


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[1] / "data_manifests" / "runs").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_registered_run_configs_load(path):
    cfg = load_run_config(path)
    assert cfg.name == path.stem and cfg.units() and len(cfg.hash()) == 64
    assert all(u[2] != "test" or u[0] < 10 for u in cfg.units())  # learned-policy runs test on inits 0-9 only


def test_calibrations_made_before_the_acceptance_rate_still_load_and_new_ones_round_trip(tmp_path):
    from srwm.eval.protocol import write_calibration

    old = Path(__file__).resolve().parents[1] / "bench/records/libero_object50_test_calibration/calibration.json"
    cal = load_calibration(old)
    assert "validation_acceptance" not in json.loads(old.read_text())["generators"]["srwm"]
    assert cal.generators["srwm"].validation_acceptance is None and cal.generators["srwm"].best_fixed_id == 1
    import dataclasses
    g = dataclasses.replace(cal.generators["srwm"], validation_acceptance=0.33, validation_no_violation=0.5)
    write_calibration(dataclasses.replace(cal, generators={"srwm": g}), tmp_path / "c.json")
    back = load_calibration(tmp_path / "c.json").generators["srwm"]
    assert (back.validation_acceptance, back.validation_no_violation) == (0.33, 0.5)


def test_only_the_rules_that_score_and_replan_run_with_the_calibrated_eta():
    from srwm.records.outcomes import RULES

    for r in ("selector", "full_resampling", "suffix_repair"):
        assert rule_eta(r, 0.25) == 0.25
    for r in set(RULES) - {"selector", "full_resampling", "suffix_repair"}:
        assert rule_eta(r, 0.25) == float("-inf")  # every chunk accepted: no resampling, no safe-stop on score
