"""The lr schedule, the FM-divergence rejection and the FM tie-break of checkpoint acceptance (no simulator)."""

import math

import pytest
from srwm.train.acceptance import Acceptance
from srwm.train.config import AcceptanceConfig, TrainConfig, load_train_config, with_defaults
from srwm.train.loop import lr_lambda


def _m(fm, acc=1.0, gap=1.0):
    return {"shuffle_gap": gap, "rank_acc": acc, "binding_acc": 0.9, "relation_auroc": 0.9, "phase_macro_f1": 0.9,
            "fm_action_error": fm}


def test_lr_warms_up_then_decays_by_cosine_to_the_floor_and_stays():
    cfg = TrainConfig(lr=1e-3, warmup_steps=10, max_steps=110, lr_floor=0.05)
    f = lr_lambda(cfg)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.05 + 0.95 * 0.5)  # half way: cos(pi/2) = 0
    assert f(35) == pytest.approx(0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi / 4)))
    assert f(110) == pytest.approx(0.05) and f(10_000) == pytest.approx(0.05)
    vals = [f(s) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))  # monotone non-increasing after warmup
    # decay over its own horizon, shorter than max_steps
    g = lr_lambda(TrainConfig(warmup_steps=10, max_steps=1000, lr_decay_steps=110, lr_floor=0.0))
    assert g(110) == pytest.approx(0.0) and g(500) == pytest.approx(0.0) and g(60) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="lr_floor"):
        TrainConfig(lr_floor=1.5)
    with pytest.raises(ValueError, match="lr_decay_steps"):
        TrainConfig(warmup_steps=50, lr_decay_steps=50)


def test_registered_cpu_configs_decay_to_their_floor_within_max_steps():
    for name in ("libero_object_cpu", "libero_object_lewm_cpu"):
        cfg = load_train_config(f"data_manifests/train/{name}.toml")
        f = lr_lambda(cfg)
        assert f(cfg.max_steps) == pytest.approx(cfg.lr_floor) and cfg.lr_floor < 0.5
        assert cfg.acceptance.max_fm_growth is not None


def test_a_checkpoint_whose_fm_error_grew_many_fold_is_not_eligible():
    acc = Acceptance(AcceptanceConfig(max_fm_growth=3.0))
    assert acc.judge(1, _m(0.50)).eligible
    assert acc.judge(2, _m(0.25)).eligible  # the best so far
    assert acc.judge(3, _m(0.70)).eligible  # 2.8 x best: within the registered growth
    v = acc.judge(4, _m(4.4))  # 17.6 x best, RankAcc still perfect
    assert not v.eligible and any("fm_action_error diverged" in r for r in v.reasons)
    assert not acc.judge(5, _m(float("nan"))).eligible
    assert not acc.judge(6, _m(float("inf"))).eligible
    assert acc.judge(7, _m(0.6)).eligible  # recovered: judged against the lowest seen (0.25), not the last
    # the diverged ones are never selected, even with the best select metric
    acc.judge(8, _m(8e7, acc=1.0, gap=9.0))
    assert acc.selected().step in (2,)
    # not registered: no FM check (old behaviour)
    off = Acceptance(AcceptanceConfig())
    off.judge(1, _m(0.2))
    assert off.judge(2, _m(1e9)).eligible
    with pytest.raises(ValueError, match="max_fm_growth"):
        AcceptanceConfig(max_fm_growth=0.5)


def test_a_tie_in_the_select_metric_breaks_on_lower_fm_error_then_the_earlier_step():
    acc = Acceptance(AcceptanceConfig())
    acc.judge(576, _m(0.615, acc=1.0))
    acc.judge(800, _m(0.9, acc=0.98))
    acc.judge(4000, _m(0.198, acc=1.0))  # same RankAcc as 576, 3x lower FM error
    acc.judge(4032, _m(0.198, acc=1.0))  # a full tie: the earlier one stays
    assert acc.selected().step == 4000
    assert acc.selection_info()["tie_break"].startswith("lower fm_action_error")
    better = Acceptance(AcceptanceConfig())
    better.judge(1, _m(0.1, acc=0.9))
    better.judge(2, _m(5.0, acc=0.95))  # a higher select metric wins whatever its FM error
    assert better.selected().step == 2


def test_runs_written_before_a_field_existed_resume_with_its_default():
    saved = TrainConfig().to_dict()
    del saved["lr_floor"], saved["acceptance"]["max_fm_growth"]
    filled = with_defaults(saved, TrainConfig().to_dict())
    assert filled == TrainConfig().to_dict()
    # a registered floor table is taken as saved, never completed from the defaults
    part = {"acceptance": {"floor": {"binding_acc": 0.5}}}
    assert with_defaults(part, TrainConfig().to_dict())["acceptance"]["floor"] == {"binding_acc": 0.5}
