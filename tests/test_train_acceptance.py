"""Checkpoint acceptance and the validation metrics on hand-made values."""

import json
import sys
import types

import numpy as np
import pytest
import torch

from srwm.model.config import cpu_config
from srwm.model.factory import build_model
from srwm.inputs import InstructionVocabulary
from srwm.model.pretrained import load_policy
from srwm.records import checkpoint as ck
from srwm.train.acceptance import Acceptance
from srwm.train.config import AcceptanceConfig
from srwm.train.metrics import MetricAccumulator, auroc, macro_f1

torch.set_num_threads(1)


def _m(gap, acc, bind=0.9, rel=0.9, f1=0.8):
    return {"shuffle_gap": gap, "rank_acc": acc, "binding_acc": bind, "relation_auroc": rel, "phase_macro_f1": f1}


def test_a_checkpoint_failing_the_registered_shuffle_margin_is_never_selected():
    acc = Acceptance(AcceptanceConfig(min_shuffle_gap=0.05, min_rank_acc=0.5))
    assert acc.judge(1, _m(0.10, 0.70)).eligible
    v = acc.judge(2, _m(0.01, 0.99))  # the best RankAcc, but below the registered margin
    assert not v.eligible and "shuffle_gap" in v.reasons[0]
    assert acc.judge(3, _m(0.08, 0.80)).eligible
    assert acc.selected().step == 3
    assert not acc.judge(4, _m(None, None)).eligible  # no pairs: margin unknown, not passed
    # semantic collapse: relation AUROC falls to half of the best seen
    v = acc.judge(5, _m(0.2, 0.95, rel=0.4))
    assert not v.eligible and any("relation_auroc" in r for r in v.reasons)
    assert acc.selected().step == 3
    none = Acceptance(AcceptanceConfig(min_shuffle_gap=1.0))
    none.judge(1, _m(0.5, 0.9))
    assert none.selected() is None and none.selection_info()["step"] is None


def test_closed_loop_hook_ranks_eligible_checkpoints(tmp_path, monkeypatch):
    mod = types.ModuleType("fake_closed_loop")
    calls = []
    mod.success = lambda path, step: calls.append(step) or {1: 0.9, 2: 0.2, 3: 0.4}[step]
    monkeypatch.setitem(sys.modules, "fake_closed_loop", mod)
    acc = Acceptance(AcceptanceConfig(closed_loop_hook="fake_closed_loop:success"))
    acc.judge(1, _m(0.1, 0.6), tmp_path)
    acc.judge(2, _m(-0.1, 0.9), tmp_path)  # ineligible: the hook is not even run
    acc.judge(3, _m(0.2, 0.9), tmp_path)
    assert calls == [1, 3] and acc.selected().step == 1


def test_selection_is_what_load_policy_loads_and_thresholds_cannot_change(tmp_path):
    torch.manual_seed(0)
    model = build_model(cpu_config(), "lewm_fm")
    vocab = InstructionVocabulary.from_instructions(["open the drawer"])
    stats = {"action": {"mean": [0.0] * 7, "std": [1.0] * 7}, "observation.state": {"mean": [0.0] * 8, "std": [1.0] * 8}}
    for step in (1, 2):
        ck.save_checkpoint(tmp_path, step, model, "lewm_fm", vocab, stats, {"step": step})
    acc = Acceptance(AcceptanceConfig(min_shuffle_gap=0.05))
    acc.judge(1, _m(0.1, 0.7))
    acc.judge(2, _m(0.0, 0.9))
    acc.write(tmp_path)
    pol = load_policy(tmp_path)
    assert pol.info["selection"]["how"] == "selected" and pol.info["selection"]["step"] == 1
    assert pol.info["selection"]["split"] == "val" and pol.info["step"] == 1
    assert json.loads((tmp_path / "acceptance.json").read_text())["verdicts"][1]["eligible"] is False
    with pytest.raises(ValueError, match="cannot change"):
        Acceptance.read(tmp_path, AcceptanceConfig(min_shuffle_gap=0.0))


def test_auroc_and_macro_f1_known_values():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert auroc(np.array([0.5, 0.5]), np.array([0, 1])) == pytest.approx(0.5)  # ties count half
    assert auroc(np.array([0.1, 0.2]), np.array([1, 1])) is None
    # classes 0 and 2 present: F1(0) = 2/3 (tp 1, fn 1), F1(2) = 2/3 (tp 1, fp 1) -> 2/3; class 1 absent from labels
    assert macro_f1(np.array([0, 2, 2]), np.array([0, 0, 2]), 3) == pytest.approx(2 / 3)
    assert macro_f1(np.array([]), np.array([]), 3) is None


def test_metric_accumulator_masks_undefined_labels():
    b, j, L = 2, 2, 2
    heads = {"establish": torch.zeros(b, j + 1, L), "preserve": torch.zeros(b, j + 1, L), "phase": torch.zeros(b, j + 1, 3)}
    heads["establish"][0, 1:, 0] = 5.0  # confident true where the label is 1
    heads["phase"][:, 1:, 1] = 5.0  # predicts phase 1 everywhere
    out = {
        "score_pos": torch.tensor([1.0, 0.0]), "score_neg": torch.tensor([[0.5, 9.0], [0.2, -1.0]]), "heads": heads,
        "role_patch_attention": torch.tensor([[[0.1, 0.7, 0.1, 0.1]], [[0.7, 0.1, 0.1, 0.1]]]),
        "role_geometry": torch.zeros(b, 1, 10),
    }
    labels = {
        "mask.negative": torch.tensor([[1.0, 0.0], [1.0, 1.0]]),  # the 9.0 negative is not a registered pair
        "target_patch": torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.5, 0.5]]), "mask.target_patch": torch.tensor([1.0, 1.0]),
        "target_center": torch.full((b, 2, 2), 0.3), "mask.target_center": torch.tensor([[1.0, 0.0], [0.0, 0.0]]),
        "establish": torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]]),
        "mask.establish": torch.tensor([[[1.0, 1.0], [1.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]]),
        "preserve": torch.ones(b, j, L), "mask.preserve": torch.zeros(b, j, L),  # nothing defined
        "phase": torch.tensor([[1, 1], [2, 0]]), "mask.phase": torch.tensor([[1.0, 1.0], [0.0, 0.0]]),
    }
    acc = MetricAccumulator(role_names=("target",), num_phases=3)
    acc.add(out, labels, None, None)
    r = acc.result()
    # pairs: (1.0, 0.5), (0.0, 0.2), (0.0, -1.0): 2 of 3 ranked right; gap mean (0.5 - 0.2 + 1.0) / 3
    assert r["n_pairs"] == 3 and r["rank_acc"] == pytest.approx(2 / 3) and r["shuffle_gap"] == pytest.approx(1.3 / 3)
    assert r["binding_acc"] == pytest.approx(0.5)  # row 0 hits its footprint, row 1 misses
    assert r["role_error"] == pytest.approx(float(np.hypot(0.3, 0.3)))  # one defined view
    # establish, valid labels only: 2 positives above 2 negatives; preserve has no valid label
    assert r["relation_auroc"] == pytest.approx(1.0) and r["relation_auroc_establish"] == pytest.approx(1.0)
    assert r["relation_auroc_preserve"] is None
    assert r["phase_macro_f1"] == pytest.approx(1.0)  # the masked row 1 labels never count
    assert r["fm_action_error"] is None


def _typed(model: dict, kin: dict, n: dict, gap: dict) -> dict:
    """Validation metrics with per-type figures; pooled figures as a shortcut-explained model would show."""
    return {**_m(0.5, 1.0), "rank_acc_by_type": model, "kinematic_rank_acc_by_type": kin,
            "n_pairs_by_type": n, "shuffle_gap_by_type": gap}


def test_near_chance_acceptance_reads_only_types_the_kinematic_scorer_cannot_separate():
    cfg = AcceptanceConfig(min_shuffle_gap=0.05, min_rank_acc=0.5, kinematic_near_chance=0.6,
                           min_margin_over_kinematic=0.05)
    acc = Acceptance(cfg)
    kin, n = {"segment_shuffle": 1.0, "release_timing": 0.5, "cross_trajectory": 0.55}, \
        {"segment_shuffle": 30, "release_timing": 10, "cross_trajectory": 30}
    # perfect where kinematics separates, chance where it does not: pooled RankAcc 1.0 hides it
    v = acc.judge(1, _typed({"segment_shuffle": 1.0, "release_timing": 0.5, "cross_trajectory": 0.5}, kin, n,
                            {"segment_shuffle": 0.9, "release_timing": 0.0, "cross_trajectory": 0.01}))
    assert not v.eligible
    assert v.metrics["acceptance_types"] == ["cross_trajectory", "release_timing"]
    # pair-weighted over the two near-chance types: (10 x 0.5 + 30 x 0.5) / 40; kinematic (5 + 16.5) / 40
    assert v.metrics["acceptance_rank_acc"] == pytest.approx(0.5)
    assert v.metrics["acceptance_kinematic_rank_acc"] == pytest.approx(21.5 / 40)
    assert any("shortcut explains" in r for r in v.reasons) and any("shuffle_gap" in r for r in v.reasons)
    v = acc.judge(2, _typed({"segment_shuffle": 1.0, "release_timing": 0.8, "cross_trajectory": 0.7}, kin, n,
                            {"segment_shuffle": 0.9, "release_timing": 0.2, "cross_trajectory": 0.1}))
    assert v.eligible, v.reasons
    assert v.metrics["acceptance_rank_acc"] == pytest.approx((8 + 21) / 40)
    assert v.metrics["acceptance_shuffle_gap"] == pytest.approx((2 + 3) / 40)
    assert acc.selected().step == 2
    # no type near chance: nothing measures the world model, so nothing is eligible
    v = acc.judge(3, _typed({"segment_shuffle": 1.0}, {"segment_shuffle": 0.9}, {"segment_shuffle": 5},
                            {"segment_shuffle": 0.9}))
    assert not v.eligible and "near chance" in v.reasons[0]


def test_near_chance_option_keeps_earlier_acceptance_hashes_and_is_checked():
    assert "kinematic_near_chance" not in AcceptanceConfig().to_dict()
    assert AcceptanceConfig().sha256() == AcceptanceConfig(min_margin_over_kinematic=0.3).sha256()
    assert AcceptanceConfig(kinematic_near_chance=0.6).to_dict()["min_margin_over_kinematic"] == 0.05
    with pytest.raises(ValueError, match="kinematic_near_chance"):
        AcceptanceConfig(kinematic_near_chance=0.3)
