"""Model fixes of issue 11: padded leaves ignored, active-leaf queries, in-model normalisation,
vocabulary size checked, a missing future is an error."""

import dataclasses

import pytest
import torch

from srwm.model.config import cpu_config
from srwm.model.factory import build_model
from srwm.inputs import random_inputs
from srwm.inputs import InstructionVocabulary
from srwm.model.selector import StageAwareSelector, predictive_uncertainty

torch.set_num_threads(1)

CFG = cpu_config()
CFG = dataclasses.replace(CFG, entity=dataclasses.replace(CFG.entity, drop_proposal_set=0.0, drop_proposal=0.0, drop_bias=0.0))
J, L = CFG.num_segments, CFG.max_leaves


def _heads(b=2, k=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = J + 1
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return {
        "contact": r(b, k, m), "grasp": r(b, k, m), "conjunction": r(b, k, m), "establish": r(b, k, m, L),
        "preserve": r(b, k, m, L), "phase": r(b, k, m, CFG.num_phases), "phase_valid": r(b, k, J),
        "fixture_state": r(b, k, m, L), "fixture_joint": r(b, k, m, L), "stage": r(b, k, m, CFG.heads.stage_dim),
    }


def test_selector_and_uncertainty_ignore_padded_leaves():
    torch.manual_seed(0)
    sel = StageAwareSelector(CFG.heads, J, L, L, CFG.num_phases)
    heads = _heads()
    lm = torch.zeros(2, L, dtype=torch.bool)
    lm[:, :2] = True
    other = {k: v.clone() for k, v in heads.items()}
    for key in ("establish", "preserve", "fixture_state"):
        other[key][..., 2:] = torch.randn_like(other[key][..., 2:]) * 10  # garbage in the padded slots
    a, b = sel.select(heads, lm), sel.select(other, lm)
    torch.testing.assert_close(a.scores, b.scores)
    torch.testing.assert_close(a.uncertainty, b.uncertainty)
    assert torch.equal(a.violation_segment, b.violation_segment)
    # without the mask the padded slots do change the score and u_k
    assert not torch.allclose(sel.select(heads).scores, sel.select(other).scores)
    assert not torch.allclose(predictive_uncertainty(heads), predictive_uncertainty(other))


def test_decide_and_replan_use_the_leaf_mask_of_the_inputs():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").eval()
    inp = random_inputs(CFG, 2, training=False)
    out = model.replan(inp, 3)
    sel_masked, _, _ = model.score(model.encode(inp), out["candidates"], inp.leaf_mask)
    torch.testing.assert_close(out["selection"].scores, sel_masked.scores)
    sel_all, _, _ = model.score(model.encode(inp), out["candidates"], None)
    assert not torch.allclose(sel_all.uncertainty, sel_masked.uncertainty)


def test_target_query_follows_the_active_leaf():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").eval()
    with torch.no_grad():
        for lin in model.binder.leaf_out.values():
            lin.weight.normal_(0, 0.5)
    inp = random_inputs(CFG, 2, training=False)
    enc = model.encode(inp)
    w = enc.extras["active_leaf"]  # (B, L) at the current frame
    assert w.shape == (2, L)
    torch.testing.assert_close(w.sum(-1), torch.ones(2))
    assert torch.all(w[:, 2:] == 0)  # padded leaves never attended
    # a real second leaf changes the target state; a padded one does not
    inp2 = dataclasses.replace(inp, leaf_mask=torch.ones_like(inp.leaf_mask))
    assert not torch.allclose(model.encode(inp2).z, enc.z)


def test_normalisation_inside_the_model_raw_in_raw_out():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").eval()
    inp = random_inputs(CFG, 2, training=False)
    seeds = torch.tensor([[1, 2], [3, 4]])
    before = model.generate(model.encode(inp), 2, seeds=seeds)
    a_mean, a_std = [0.1 * i for i in range(7)], [0.5 + 0.1 * i for i in range(7)]
    s_mean, s_std = [1.0] * 8, [2.0] * 8
    model.set_norm_stats({"action": {"mean": a_mean, "std": a_std}, "observation.state": {"mean": s_mean, "std": s_std}})
    sd = model.state_dict()
    assert torch.allclose(sd["action_std"], torch.tensor(a_std)) and "state_mean" in sd
    # same noise: generated raw chunk = un-normalised normalised sample
    shift = inp.state * 2.0 + 1.0  # raw state that normalises back to the old inputs
    after = model.generate(model.encode(dataclasses.replace(inp, state=shift)), 2, seeds=seeds)
    torch.testing.assert_close(after, before * torch.tensor(a_std) + torch.tensor(a_mean), atol=1e-5, rtol=1e-5)
    # repair keeps the raw prefix exactly
    pm = torch.zeros(2, CFG.chunk_len, dtype=torch.bool)
    pm[:, :4] = True
    rep = model.generate(model.encode(inp), 2, prefix=after[:, 0], prefix_mask=pm)
    assert torch.equal(rep[:, :, :4], after[:, 0:1, :4].expand(-1, 2, -1, -1))
    with pytest.raises(ValueError, match="observation.state"):
        model.set_norm_stats({"action": {"mean": a_mean, "std": a_std}})
    with pytest.raises(ValueError, match="7"):
        model.set_norm_stats({"action": {"mean": [0.0], "std": [1.0]}, "observation.state": {"mean": s_mean, "std": s_std}})


def test_vocabulary_size_and_missing_future_are_errors():
    model = build_model(CFG, "lewm_fm").train()
    inp = random_inputs(CFG, 2)
    bad = dataclasses.replace(inp, instruction_ids=inp.instruction_ids.clone())
    bad.instruction_ids[0, 1] = CFG.instruction.vocab_size
    with pytest.raises(ValueError, match="vocab_size"):
        model(bad)
    with pytest.raises(ValueError, match="future_state"):
        model(dataclasses.replace(inp, future_state=None))
    big = InstructionVocabulary(tuple(f"w{i}" for i in range(CFG.instruction.vocab_size + 1)))
    with pytest.raises(ValueError, match="vocab_size"):
        big.check_fits(CFG.instruction)
