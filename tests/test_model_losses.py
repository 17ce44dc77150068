"""The eleven losses: values on hand-checked inputs, and masked-out entries contribute nothing."""

import math

import pytest
import torch
import torch.nn.functional as F

from srwm.model import losses as L

torch.set_num_threads(1)


def _garbage(x, keep, value=float("nan")):
    """Put NaN in every masked-out entry."""
    return torch.where(keep, x, torch.full_like(x, value))


def _check_masked(fn, preds, targets, mask, sub):
    """fn(preds, targets, mask) must equal fn on the kept entries only and give zero grad elsewhere."""
    keep = mask.bool()
    while keep.dim() < preds.dim():
        keep = keep[..., None]
    keep = keep.expand_as(preds)
    p = _garbage(preds, keep).requires_grad_(True)
    t = _garbage(targets, keep) if targets.shape == preds.shape else targets
    val = fn(p, t, mask)
    assert torch.isfinite(val)
    torch.testing.assert_close(val, sub)
    val.backward()
    assert torch.all(p.grad[~keep] == 0)
    assert p.grad[keep].abs().sum() > 0


def test_masked_bce_and_mean():
    x, y = torch.randn(3, 4), torch.randint(0, 2, (3, 4)).float()
    m = torch.rand(3, 4) > 0.4
    ref = F.binary_cross_entropy_with_logits(x[m], y[m])
    _check_masked(L.masked_bce, x, y, m, ref)
    assert L.masked_mean(torch.ones(2, 2), torch.zeros(2, 2, dtype=torch.bool)) == 0


def test_contact_loss_masks():
    c, g = torch.randn(2, 4), torch.randn(2, 4)
    yc, yg = torch.randint(0, 2, (2, 4)).float(), torch.randint(0, 2, (2, 4)).float()
    m = torch.tensor([[1, 1, 0, 0], [0, 1, 1, 1]], dtype=torch.bool)
    ref = F.binary_cross_entropy_with_logits(c[m], yc[m]) + F.binary_cross_entropy_with_logits(g[m], yg[m])
    _check_masked(lambda p, t, mm: L.contact_loss(p, _garbage(g, mm), t, yg, mm), c, yc, m, ref)


def test_predicate_and_preserve_loss_masks_per_leaf():
    e, y = torch.randn(2, 4, 3), torch.randint(0, 2, (2, 4, 3)).float()
    m = torch.rand(2, 4, 3) > 0.5
    conj, yconj = torch.randn(2, 4), torch.randint(0, 2, (2, 4)).float()
    mc = torch.ones(2, 4, dtype=torch.bool)
    ref = F.binary_cross_entropy_with_logits(e[m], y[m]) + 0.5 * F.binary_cross_entropy_with_logits(conj, yconj)
    _check_masked(lambda p, t, mm: L.predicate_loss(p, t, mm, conj, yconj, mc, 0.5), e, y, m, ref)
    _check_masked(L.preserve_loss, e, y, m, F.binary_cross_entropy_with_logits(e[m], y[m]))


def test_phase_loss_masks():
    logits, phase = torch.randn(2, 4, 8), torch.randint(0, 8, (2, 4))
    m = torch.tensor([[1, 0, 1, 0], [1, 1, 0, 0]], dtype=torch.bool)
    phase_pad = torch.where(m, phase, torch.full_like(phase, -7))  # invalid ids under the mask
    v, yv = torch.randn(2, 4), torch.ones(2, 4)
    mv = torch.zeros(2, 4, dtype=torch.bool)
    ref = F.cross_entropy(logits[m], phase[m])
    _check_masked(lambda p, t, mm: L.phase_loss(p, phase_pad, mm, v, yv, mv, 2.0), logits, phase.float(), m, ref)
    full = L.phase_loss(logits, phase, None, v, yv, None, 2.0)
    torch.testing.assert_close(full, F.cross_entropy(logits.reshape(-1, 8), phase.reshape(-1)) + 2.0 * F.binary_cross_entropy_with_logits(v, yv))


def test_fixture_loss_masks():
    s, ys = torch.randn(2, 4, 2), torch.randint(0, 2, (2, 4, 2)).float()
    j, yj = torch.randn(2, 4, 2), torch.randn(2, 4, 2)
    m = torch.rand(2, 4, 2) > 0.5
    ref = F.binary_cross_entropy_with_logits(s[m], ys[m]) + 0.3 * F.smooth_l1_loss(j[m], yj[m])
    _check_masked(lambda p, t, mm: L.fixture_loss(p, t, _garbage(j, mm), _garbage(yj, mm), mm, 0.3), s, ys, m, ref)


def test_dynamics_loss_masks_and_stop_gradient():
    pred, tgt = torch.randn(2, 4, 5, 8), torch.randn(2, 4, 5, 8)
    m = torch.rand(2, 4, 5) > 0.5
    ref = (1 - F.cosine_similarity(pred[m], tgt[m], dim=-1) + F.smooth_l1_loss(pred[m], tgt[m], reduction="none").mean(-1)).mean()
    _check_masked(L.dynamics_loss, pred, tgt, m, ref)
    t = tgt.clone().requires_grad_(True)
    assert not L.dynamics_loss(pred, t).requires_grad  # stop-gradient target
    assert L.dynamics_loss(tgt, tgt) < 1e-6


def test_flow_matching_and_suffix_losses_masks():
    v, t = torch.randn(2, 8, 7), torch.randn(2, 8, 7)
    m = torch.zeros(2, 8, dtype=torch.bool)
    m[0, 3:] = True
    ref = (v[m] - t[m]).square().sum(-1).mean()
    _check_masked(L.flow_matching_loss, v, t, m, ref)
    _check_masked(L.suffix_inpainting_loss, v, t, m, ref)
    assert L.flow_matching_loss(t, t) == 0


def test_ranking_loss():
    pos = torch.tensor([1.0, 0.0])
    neg = torch.tensor([[0.0, 2.0], [-1.0, 0.2]])
    # hinge: [0.5-1+0, 0.5-1+2] -> [0, 1.5]; [0.5+0-1, 0.5+0.2] -> [0, 0.7]
    torch.testing.assert_close(L.ranking_loss(pos, neg, 0.5), torch.tensor((1.5 + 0.7) / 4))
    m = torch.tensor([[True, False], [True, True]])
    _check_masked(lambda p, t, mm: L.ranking_loss(pos, p, 0.5, mm), neg, neg, m, torch.tensor(0.7 / 3))
    assert L.ranking_loss(pos, neg[:, :0]) == 0


def test_role_binding_loss_masks():
    att = torch.softmax(torch.randn(2, 2, 10), -1)
    tgt = torch.softmax(torch.randn(2, 2, 10), -1)
    g, tg = torch.rand(2, 2, 4), torch.rand(2, 2, 4)
    m = torch.tensor([[1, 0], [1, 1]], dtype=torch.bool)
    ce = -(tgt * att.log()).sum(-1)
    geo = F.smooth_l1_loss(g, tg, reduction="none").mean(-1)
    ref = (ce + 2.0 * geo)[m].mean()
    att_g = torch.where(m[..., None], att, torch.full_like(att, float("nan"))).requires_grad_(True)
    val = L.role_binding_loss(att_g, torch.where(m[..., None], tgt, torch.nan), g, tg, m, 2.0)
    torch.testing.assert_close(val, ref)
    val.backward()
    assert torch.all(att_g.grad[~m] == 0)
    # attention equal to the target footprint minimises the CE term
    assert L.role_binding_loss(tgt, tgt, g, g, m) < L.role_binding_loss(att, tgt, g, g, m) + 1e-6


def test_sigreg_separates_gaussian_from_collapse():
    g = torch.Generator().manual_seed(0)
    gauss = torch.randn(512, 16, generator=g)
    collapsed = torch.randn(512, 1, generator=g).expand(512, 16) * 0.01 + 3.0
    s_g = L.sigreg(gauss, generator=torch.Generator().manual_seed(1))
    s_c = L.sigreg(collapsed, generator=torch.Generator().manual_seed(1))
    assert s_g < 2.0 < s_c
    assert L.sigreg(torch.randn(3, 64, 16, generator=g)).dim() == 0  # (T, N, D) per-step tests
    x = torch.randn(64, 8, requires_grad=True)
    L.sigreg(x).backward()
    assert x.grad.abs().sum() > 0


def test_lewm_loss():
    pred, lat = torch.randn(4, 3, 8), torch.randn(4, 4, 8)
    v = L.lewm_loss(lat[:, 1:], lat[:, 1:], lat, lambda_sig=0.0)
    assert v == 0
    m = torch.tensor([[1, 1, 0]] * 4, dtype=torch.bool)
    v = L.lewm_loss(pred, torch.where(m[..., None], lat[:, 1:], torch.nan), lat, lambda_sig=0.0, mask=m)
    torch.testing.assert_close(v, F.mse_loss(pred[:, :2], lat[:, 1:3]))


def test_table4_weight_switches():
    w = L.table4_weights("no_semantic_heads")
    assert w.contact == w.predicate == w.preserve == w.phase == w.fixture == 0 and w.act == 1
    assert L.table4_weights("no_shuffled_negatives").shuf == 0
    assert L.table4_weights("no_preservation").preserve == 0 and L.table4_weights("no_phase").phase == 0
    with pytest.raises(KeyError):
        L.table4_weights("nope")
    assert math.isclose(L.LossWeights().sig, 0.09)


def _outputs(b=2, j=2, L=2, nn=2, p=8):
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    heads = lambda *lead: {  # noqa: E731
        "contact": r(*lead, j + 1), "grasp": r(*lead, j + 1), "conjunction": r(*lead, j + 1),
        "establish": r(*lead, j + 1, L), "preserve": r(*lead, j + 1, L), "phase": r(*lead, j + 1, p),
        "phase_valid": r(*lead, j), "fixture_state": r(*lead, j + 1, L), "fixture_joint": r(*lead, j + 1, L),
    }
    return {
        "lewm_pred": r(b, 3, 4), "lewm_target": r(b, 3, 4), "lewm_latents": r(b, 4, 4),
        "dyn_pred": r(b, j, 1, 4), "dyn_target": r(b, j, 1, 4), "heads": heads(b), "negative_heads": heads(b, nn),
        "score_pos": r(b), "score_neg": r(b, nn), "fm_velocity": r(b, 4, 7), "fm_target": r(b, 4, 7),
        "fm_act_mask": torch.ones(b, 4), "fm_suffix_mask": torch.zeros(b, 4),
    }


def test_objective_ranking_uses_only_outcome_differing_negatives():
    out = _outputs()
    m = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    _, terms = L.srwm_objective(out, {"mask.negative": m})
    ref = F.relu(0.5 - out["score_pos"][0] + out["score_neg"][0, 0])
    torch.testing.assert_close(terms["shuf"], ref)
    _, none = L.srwm_objective(out, {"mask.negative": torch.zeros(2, 2)})
    assert none["shuf"] == 0


def test_counterfactual_labels_supervise_the_negatives_heads_and_switch_off():
    out = _outputs()
    h = out["negative_heads"]
    y = torch.tensor([[[1.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [0.0, 1.0]]])  # (B, Nn, J)
    m = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])  # only negative (0, 0) was executed
    labels = {"negative.contact": y, "mask.negative.contact": m, "negative.grasp": y, "mask.negative.grasp": m}
    w = L.LossWeights(sig=0.0)  # SIGReg draws fresh directions per call: keep the totals comparable
    total, terms = L.srwm_objective(out, labels, w)
    keep = m.bool()
    ref = F.binary_cross_entropy_with_logits(h["contact"][:, :, 1:][keep], y[keep]) + F.binary_cross_entropy_with_logits(
        h["grasp"][:, :, 1:][keep], y[keep])
    torch.testing.assert_close(terms["cf.contact"], ref)
    torch.testing.assert_close(terms["group.cf"], ref)
    base = sum(terms[f"group.{g}"] for g in ("rep", "sem", "policy"))
    torch.testing.assert_close(total, base + ref)
    off, t_off = L.srwm_objective(out, labels, L.LossWeights(sig=0.0, counterfactual=0.0))
    assert "cf.contact" not in t_off
    torch.testing.assert_close(off, base)


def test_grouped_weights_and_pluggable_sigreg():
    out = _outputs()
    w = L.LossWeights(rep=2.0, sem=0.0, policy=0.5, act=3.0, sig=0.5)
    calls = []
    total, terms = L.srwm_objective(out, {}, w, sigreg_fn=lambda x: calls.append(tuple(x.shape)) or torch.tensor(4.0))
    assert calls == [(4, 2, 4)]  # (T, B, D): one test per time step, batch on dim 1
    mse = F.mse_loss(out["lewm_pred"], out["lewm_target"])
    torch.testing.assert_close(terms["lewm"], mse + 0.5 * 4.0)
    torch.testing.assert_close(total, 2.0 * terms["group.rep"] + 0.5 * terms["group.policy"])
    torch.testing.assert_close(terms["group.policy"], 3.0 * terms["act"] + terms["shuf"] + terms["suffix"])
