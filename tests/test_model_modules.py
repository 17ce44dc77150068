"""Unit tests on bare SR-WM modules (CPU, tiny config)."""

import dataclasses

import pytest
import torch

from srwm.model.backbone import LeWMBackbone
from srwm.model.config import PHASES as CFG_PHASES
from srwm.model.config import ROLES, cpu_config
from srwm.model.dynamics import ActionEncoder, GatedStateDynamics
from srwm.model.entities import GEOM_PER_VIEW, PatchTokenAugmenter, SoftEntities, SoftEntityEncoder
from srwm.model.flow_matching import FlowMatchingHead, candidate_noise
from srwm.model.heads import SemanticHeads
from srwm.inputs import InstructionVocabulary
from srwm.model.instruction import InstructionEncoder
from srwm.model.roles import RoleBinder
from srwm.model.selector import StageAwareSelector, earliest_violation, predictive_uncertainty

torch.set_num_threads(1)
CFG = cpu_config()
D = CFG.d_model
V = CFG.backbone.num_views
GRID = CFG.backbone.image_size // CFG.backbone.patch_size
P = GRID * GRID
J, H, A = CFG.num_segments, CFG.chunk_len, CFG.action_dim


def test_backbone_shapes_and_zero_init_action_conditioning():
    torch.manual_seed(0)
    bb = LeWMBackbone(CFG.backbone, CFG.segment_len, A).eval()
    img = torch.randint(0, 256, (2, 3, V, 3, 64, 64), dtype=torch.uint8)
    out = bb.encode(img)
    assert out.patch_tokens.shape == (2, 3, V, P, CFG.backbone.embed_dim)
    assert out.cls.shape == (2, 3, V, CFG.backbone.embed_dim)
    assert out.latent.shape == (2, 3, CFG.backbone.embed_dim)
    # float images in [0, 1] give the same encoding as uint8
    torch.testing.assert_close(bb.encode(img.float() / 255).latent, out.latent)
    a1 = bb.action_embedder(torch.randn(2, 3, CFG.segment_len, A))
    a2 = bb.action_embedder(torch.randn(2, 3, CFG.segment_len, A))
    p1 = bb.predictor(out.latent, a1)
    assert p1.shape == (2, 3, CFG.backbone.embed_dim)
    # AdaLN-zero: at initialisation the action cannot change the prediction
    assert torch.equal(p1, bb.predictor(out.latent, a2))
    roll = bb.predictor.rollout(out.latent, a1[:, :2], a2)
    assert roll.shape == (2, 3, CFG.backbone.embed_dim)


def test_predictor_rollout_uses_the_teacher_forced_context():
    """Step j of the rollout is the predictor on [history, predictions so far], as in training."""
    torch.manual_seed(0)
    bb = LeWMBackbone(CFG.backbone, CFG.segment_len, A).eval()
    for p in bb.predictor.parameters():  # break zero-init so actions matter
        p.data.add_(0.05 * torch.randn_like(p))
    hist, hist_act, fut = torch.randn(2, 3, 64), torch.randn(2, 2, 64), torch.randn(2, 3, 64)
    with torch.no_grad():
        roll = bb.predictor.rollout(hist, hist_act, fut)
        lat, acts = hist, hist_act
        for j in range(3):
            acts = torch.cat([acts, fut[:, j : j + 1]], 1)
            torch.testing.assert_close(roll[:, j], bb.predictor(lat, acts)[:, -1])
            lat = torch.cat([lat, roll[:, j : j + 1]], 1)


def test_predictor_is_causal():
    torch.manual_seed(0)
    bb = LeWMBackbone(CFG.backbone, CFG.segment_len, A).eval()
    for p in bb.predictor.parameters():  # break zero-init so actions matter
        p.data.add_(0.05 * torch.randn_like(p))
    lat, act = torch.randn(1, 4, 64), torch.randn(1, 4, 64)
    out = bb.predictor(lat, act)
    lat2, act2 = lat.clone(), act.clone()
    lat2[:, -1] += 1.0
    act2[:, -1] += 1.0
    out2 = bb.predictor(lat2, act2)
    torch.testing.assert_close(out[:, :-1], out2[:, :-1])
    assert not torch.allclose(out[:, -1], out2[:, -1])


def test_predictor_dropout_is_wired_from_the_config():
    torch.manual_seed(0)
    bb = LeWMBackbone(dataclasses.replace(CFG.backbone, dropout=0.5), CFG.segment_len, A)
    for p in bb.predictor.parameters():
        p.data.add_(0.05 * torch.randn_like(p))
    lat, act = torch.randn(2, 4, 64), torch.randn(2, 4, 64)
    bb.predictor.train()
    assert not torch.allclose(bb.predictor(lat, act), bb.predictor(lat, act))
    bb.predictor.eval()
    assert torch.equal(bb.predictor(lat, act), bb.predictor(lat, act))


def test_patch_augmenter():
    aug = PatchTokenAugmenter(D, V, GRID)
    x = torch.randn(2, 3, V, P, D)
    tokens, diff = aug(x)
    assert tokens.shape == (2, 3, V * P, D) and diff.shape == (2, 3, V * P, D)
    assert torch.all(diff[:, 0] == 0)
    torch.testing.assert_close(diff[:, 2, :P], x[:, 2, 0] - x[:, 1, 0])
    # view identity: identical features in both views still give different tokens
    same = torch.randn(1, 1, 1, P, D).expand(1, 1, V, P, D)
    t2, _ = aug(same)
    assert not torch.allclose(t2[0, 0, :P], t2[0, 0, P:])


def _entity_encoder(**kw):
    torch.manual_seed(0)
    ecfg = dataclasses.replace(CFG.entity, **kw)
    return SoftEntityEncoder(ecfg, D, V, GRID)


def test_entity_encoder_shapes_and_geometry():
    enc = _entity_encoder().eval()
    tokens, diff = torch.randn(2, V * P, D), torch.randn(2, V * P, D)
    e = enc(tokens, diff)
    n = CFG.entity.num_entities
    assert e.appearance.shape == (2, n, D)
    assert e.geometry.shape == (2, n, GEOM_PER_VIEW * V)
    assert e.motion.shape == (2, n, CFG.entity.motion_dim)
    assert e.confidence.shape == (2, n, 1) and bool(((e.confidence > 0) & (e.confidence < 1)).all())
    assert e.vector.shape == (2, n, enc.entity_dim)
    # one softmax over the patches of all views: views compete
    torch.testing.assert_close(e.attention.sum(-1), torch.ones(2, n))
    g = e.geometry.view(2, n, V, GEOM_PER_VIEW)
    assert bool(((g[..., :2] >= 0) & (g[..., :2] <= 1)).all())
    torch.testing.assert_close(g[..., 4].sum(-1), torch.ones(2, n))  # view masses sum to 1


def test_mask_prior_lambda_zero_equals_patch_only():
    enc = _entity_encoder().eval()
    tokens, diff = torch.randn(2, V * P, D), torch.randn(2, V * P, D)
    props = (torch.rand(2, V, 3, 16, 16) > 0.5).float()
    pmask = torch.ones(2, V, 3, dtype=torch.bool)
    patch_only = enc(tokens, diff)
    zero = enc(tokens, diff, props, pmask, lambda_seg=0.0)
    for f in dataclasses.fields(SoftEntities):
        assert torch.equal(getattr(zero, f.name), getattr(patch_only, f.name))
    with_prior = enc(tokens, diff, props, pmask, lambda_seg=5.0)
    assert not torch.allclose(with_prior.attention, patch_only.attention)


def test_mask_prior_bias_and_dropouts():
    enc = _entity_encoder()
    tokens = torch.randn(2, V * P, D)
    props = torch.zeros(2, V, 2, 16, 16)
    props[:, 0, 0, :8, :8] = 1.0  # top-left quarter of view 0
    aff = enc.mask_prior.patch_affinities(props)
    assert aff.shape == (2, V * 2, V * P)
    assert aff[:, 0, :P].sum() > 0 and aff[:, 0, P:].sum() == 0  # a proposal lives in its own view
    m = enc.mask_prior(enc.queries.expand(2, -1, -1), tokens, aff, torch.ones(2, V * 2, dtype=torch.bool))
    assert m.shape == (2, CFG.entity.num_entities, V * P)
    none_valid = enc.mask_prior(enc.queries.expand(2, -1, -1), tokens, aff, torch.zeros(2, V * 2, dtype=torch.bool))
    assert torch.equal(none_valid, torch.zeros_like(none_valid))
    # with the whole-set dropout at 1, training output equals patch-only (up to the zero bias)
    enc_drop = _entity_encoder(drop_proposal_set=1.0).train()
    diff = torch.randn(2, V * P, D)
    a = enc_drop(tokens, diff, props, torch.ones(2, V, 2, dtype=torch.bool), lambda_seg=5.0)
    b = enc_drop(tokens, diff)
    torch.testing.assert_close(a.attention, b.attention)


@pytest.mark.parametrize("drop", ["drop_proposal", "drop_bias"])
def test_mask_prior_single_proposal_and_bias_dropouts(drop):
    """At rate 1 each of the other two dropouts also gives the patch-only output in training;
    at rate 0 the prior acts in training."""
    tokens, diff = torch.randn(2, V * P, D), torch.randn(2, V * P, D)
    props = (torch.rand(2, V, 3, 16, 16, generator=torch.Generator().manual_seed(0)) > 0.5).float()
    pmask = torch.ones(2, V, 3, dtype=torch.bool)
    none = dict(drop_proposal_set=0.0, drop_proposal=0.0, drop_bias=0.0)
    on = _entity_encoder(**none).train()
    patch_only = on(tokens, diff)
    assert not torch.allclose(on(tokens, diff, props, pmask, lambda_seg=5.0).attention, patch_only.attention)
    off = _entity_encoder(**{**none, drop: 1.0}).train()
    torch.testing.assert_close(off(tokens, diff, props, pmask, lambda_seg=5.0).attention, off(tokens, diff).attention)


def _entities(b=2, t=3, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    att = torch.rand(b, t, n, V * P, generator=g).softmax(-1)
    return SoftEntities(
        appearance=torch.randn(b, t, n, D, generator=g),
        geometry=torch.rand(b, t, n, GEOM_PER_VIEW * V, generator=g),
        motion=torch.randn(b, t, n, CFG.entity.motion_dim, generator=g),
        confidence=torch.rand(b, t, n, 1, generator=g),
        attention=att,
    )


def _binder(roles=ROLES):
    torch.manual_seed(0)
    de = D + GEOM_PER_VIEW * V + CFG.entity.motion_dim + 1
    return RoleBinder(D, de, GEOM_PER_VIEW * V, CFG.state_dim, 2, CFG.history, roles)


def test_role_binder_shapes_and_entity_permutation_invariance():
    binder = _binder().eval()
    for p in binder.geom_bias.values():
        p.data.normal_()  # make the geometry bias active
    ents = _entities()
    instr = torch.randn(2, 5, D)
    imask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    q = torch.randn(2, 3, CFG.state_dim)
    rs = binder(ents, q, instr, imask)
    assert rs.tokens.shape == (2, 3, 5, D)
    assert rs.binding.shape == (2, 3, 5, 6)
    assert rs.geometry.shape == (2, 3, 5, GEOM_PER_VIEW * V)
    assert rs.patch_attention.shape == (2, 3, 5, V * P)
    torch.testing.assert_close(rs.binding.sum(-1), torch.ones(2, 3, 5))
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    rp = binder(ents.permute(perm), q, instr, imask)
    torch.testing.assert_close(rp.tokens, rs.tokens, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rp.binding, rs.binding[..., perm], atol=1e-6, rtol=1e-5)
    # roles are non-exchangeable: the five role tokens differ
    assert not torch.allclose(rs.tokens[:, :, 1], rs.tokens[:, :, 2])
    # the target query reads the instruction: another instruction rebinds the target
    rs2 = binder(ents, q, torch.randn(2, 5, D), imask)
    assert not torch.allclose(rs2.binding[:, :, 1], rs.binding[:, :, 1])
    # gripper reads proprioception
    rs3 = binder(ents, q + 1.0, instr, imask)
    assert not torch.allclose(rs3.tokens[:, :, 0], rs.tokens[:, :, 0])


def test_role_binder_geometry_bias_moves_binding_to_the_favoured_geometry():
    """u_r . g: a bias on the first view's centre-x pulls the target binding to entities on the right."""
    binder = _binder().eval()
    ents = _entities()
    args = (torch.randn(2, 3, CFG.state_dim), torch.randn(2, 5, D), None)
    first = binder(ents, *args).binding
    before = first[..., 1, :]
    with torch.no_grad():
        binder.geom_bias["target"][0] = 50.0  # geometry[0] = centre x in view 0
    second = binder(ents, *args).binding
    after = second[..., 1, :]
    x = ents.geometry[..., 0]  # (B, T, N)
    assert bool((after.argmax(-1) == x.argmax(-1)).all())
    assert bool(((after * x).sum(-1) > (before * x).sum(-1)).all())
    # u_r is per role: the goal binding does not move (the gripper's does not either)
    torch.testing.assert_close(second[..., [0, 2], :], first[..., [0, 2], :])


def test_role_binder_phase_reads_history_causally():
    binder = _binder().eval()
    ents = _entities(t=4)
    instr, q = torch.randn(2, 5, D), torch.randn(2, 4, CFG.state_dim)
    rs = binder(ents, q, instr, None)
    q2 = q.clone()
    q2[:, -1] += 3.0  # change the last frame only
    rs2 = binder(ents, q2, instr, None)
    torch.testing.assert_close(rs2.tokens[:, :-1], rs.tokens[:, :-1])  # earlier frames untouched
    assert not torch.allclose(rs2.tokens[:, -1, 4], rs.tokens[:, -1, 4])  # phase at t sees the change


def test_role_binder_subset():
    binder = _binder(("target", "goal", "relation")).eval()
    rs = binder(_entities(), torch.randn(2, 3, CFG.state_dim), torch.randn(2, 5, D), None)
    assert rs.tokens.shape == (2, 3, 3, D)
    with pytest.raises(ValueError):
        _binder(("target", "elbow"))


def test_action_encoder_shapes_and_causality():
    torch.manual_seed(0)
    enc = ActionEncoder(CFG.dynamics, D, A, CFG.segment_len, J).eval()
    a = torch.randn(2, H, A)
    tok = enc(a)
    assert tok.shape == (2, J, D)
    a2 = a.clone()
    a2[:, -CFG.segment_len :] += 1.0
    tok2 = enc(a2)
    torch.testing.assert_close(tok2[:, :-1], tok[:, :-1])
    assert not torch.allclose(tok2[:, -1], tok[:, -1])


def test_gated_dynamics_shapes_and_zero_gate_leaves_role_unchanged():
    torch.manual_seed(0)
    dyn = GatedStateDynamics(CFG.dynamics, D, 5).eval()
    z0, act = torch.randn(2, 5, D), torch.randn(2, J, D)
    instr, imask = torch.randn(2, 4, D), torch.ones(2, 4, dtype=torch.bool)
    out = dyn(z0, act, instr, imask)
    assert out.states.shape == (2, J, 5, D) and out.gates.shape == (2, J, 5, D)
    r = 1  # close the target gate completely
    with torch.no_grad():
        dyn.gate.weight[r].zero_()
        dyn.gate.bias[r].fill_(-1e4)
    out = dyn(z0, act, instr, imask)
    assert torch.equal(out.gates[:, :, r], torch.zeros_like(out.gates[:, :, r]))
    for j in range(J):
        assert torch.equal(out.states[:, j, r], z0[:, r])
    others = [i for i in range(5) if i != r]
    assert not torch.allclose(out.states[:, -1, others], z0[:, others])
    # the action changes the prediction
    out2 = dyn(z0, act + 1.0, instr, imask)
    assert not torch.allclose(out2.states[:, :, 0], out.states[:, :, 0])


def test_untyped_dynamics_is_slot_equivariant():
    torch.manual_seed(0)
    dyn = GatedStateDynamics(CFG.dynamics, D, None).eval()
    z0, act = torch.randn(2, 6, D), torch.randn(2, J, D)
    perm = torch.tensor([2, 0, 1, 5, 3, 4])
    a = dyn(z0, act).states
    b = dyn(z0[:, perm], act).states
    torch.testing.assert_close(b, a[:, :, perm], atol=1e-5, rtol=1e-5)


def test_semantic_heads_shapes():
    torch.manual_seed(0)
    heads = SemanticHeads(CFG.heads, D, 5, CFG.max_leaves, CFG.max_fixtures, CFG.num_phases, True)
    leaves = heads.leaf_context(2, torch.randn(2, 5, D), torch.ones(2, 5, dtype=torch.bool))
    assert leaves.shape == (2, CFG.max_leaves, D)
    out = heads(torch.randn(2, J + 1, 5, D), leaves)
    m, L, F_ = J + 1, CFG.max_leaves, CFG.max_fixtures
    expect = {
        "contact": (2, m), "grasp": (2, m), "conjunction": (2, m), "establish": (2, m, L), "preserve": (2, m, L),
        "phase": (2, m, CFG.num_phases), "phase_valid": (2, J), "fixture_state": (2, m, F_), "fixture_joint": (2, m, F_),
        "stage": (2, m, CFG.heads.stage_dim),
    }
    assert {k: tuple(v.shape) for k, v in out.items()} == expect


def _fm():
    torch.manual_seed(0)
    fm = FlowMatchingHead(CFG.flow, A, H, D).eval()
    for blk in fm.blocks:  # break zero-init so the network is not trivially the identity
        blk.ada[1].weight.data.normal_(0, 0.05)
    return fm


def test_fm_velocity_shape():
    fm = _fm()
    v = fm(torch.randn(3, H, A), torch.rand(3), torch.randn(3, 7, D), torch.ones(3, 7, dtype=torch.bool))
    assert v.shape == (3, H, A)


def test_fm_candidates_differ_and_are_reproducible_from_seeds():
    fm = _fm()
    cond, cmask = torch.randn(2, 7, D), torch.ones(2, 7, dtype=torch.bool)
    seeds = torch.tensor([[11, 12, 13, 14], [21, 22, 23, 24]])
    a = fm.sample(cond, cmask, 4, steps=4, seeds=seeds)
    assert a.shape == (2, 4, H, A)
    for b in range(2):
        for i in range(4):
            for k in range(i + 1, 4):
                assert not torch.allclose(a[b, i], a[b, k])
    assert torch.equal(a, fm.sample(cond, cmask, 4, steps=4, seeds=seeds))
    # a candidate depends only on its own seed, not on the rest of the batch
    alone = fm.sample(cond[1:], cmask[1:], 1, steps=4, seeds=torch.tensor([[23]]))
    torch.testing.assert_close(alone[0, 0], a[1, 2], atol=1e-5, rtol=1e-5)
    assert torch.equal(candidate_noise(torch.tensor([[5]]), (H, A)), candidate_noise(torch.tensor([[5]]), (H, A)))
    # more steps changes the integration
    assert not torch.allclose(a, fm.sample(cond, cmask, 4, steps=8, seeds=seeds))
    # noise_scale 0 integrates from zero noise: every seed gives the same chunk; 0.5 lies between
    zero = fm.sample(cond, cmask, 4, steps=4, seeds=seeds, noise_scale=0.0)
    assert torch.allclose(zero[:, :1].expand_as(zero), zero)
    half = fm.sample(cond, cmask, 4, steps=4, seeds=seeds, noise_scale=0.5)
    assert (half - zero).abs().mean() < (a - zero).abs().mean()


def test_fm_suffix_inpainting_pins_prefix_exactly():
    fm = _fm()
    cond = torch.randn(2, 7, D)
    prefix = torch.randn(2, H, A) * 3
    mask = torch.zeros(2, H, dtype=torch.bool)
    mask[0, : H // 2] = True
    mask[1, : H // 4] = True
    out = fm.sample(cond, None, 3, steps=5, prefix=prefix, prefix_mask=mask)
    for b in range(2):
        for k in range(3):
            assert torch.equal(out[b, k][mask[b]], prefix[b][mask[b]])
            assert not torch.allclose(out[b, k][~mask[b]], prefix[b][~mask[b]])
    # the suffix is resampled differently per candidate
    assert not torch.allclose(out[0, 0, H // 2 :], out[0, 1, H // 2 :])


def _heads_logits(b=2, k=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    m, L, F_ = J + 1, CFG.max_leaves, CFG.max_fixtures
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return {
        "contact": r(b, k, m), "grasp": r(b, k, m), "conjunction": r(b, k, m), "establish": r(b, k, m, L),
        "preserve": r(b, k, m, L), "phase": r(b, k, m, CFG.num_phases), "phase_valid": r(b, k, J),
        "fixture_state": r(b, k, m, F_), "fixture_joint": r(b, k, m, F_), "stage": r(b, k, m, CFG.heads.stage_dim),
    }


def test_selector_scores_uncertainty_and_violation():
    torch.manual_seed(0)
    sel = StageAwareSelector(CFG.heads, J, CFG.max_leaves, CFG.max_fixtures, CFG.num_phases)
    heads = _heads_logits()
    s = sel.select(heads)
    assert s.scores.shape == (2, 3) and s.uncertainty.shape == (2, 3) and s.violation_segment.shape == (2, 3)
    assert s.best.shape == (2,)
    assert bool(((s.uncertainty >= 0) & (s.uncertainty <= 1)).all())
    # confident, violation-free rollout
    big = 20.0
    clean = {k: torch.full_like(v, -big) for k, v in heads.items()}
    clean["phase_valid"] = torch.full_like(heads["phase_valid"], big)
    clean["phase"] = torch.full_like(heads["phase"], -big)
    clean["phase"][..., 0] = big
    assert bool((earliest_violation(clean) == J).all())
    assert float(predictive_uncertainty(clean).max()) < 1e-3
    # invalid phase transition into boundary 3 (segment index 2)
    bad = {k: v.clone() for k, v in clean.items()}
    bad["phase_valid"][0, 1, 2] = -big
    # an established leaf that is not preserved at boundary 2 (segment index 1)
    bad["establish"][1, 0, 1, 0] = big
    bad["preserve"][1, 0, 2, 0] = -big
    j = earliest_violation(bad)
    assert j[0, 1] == 2 and j[1, 0] == 1 and j[0, 0] == J
    # a leaf masked out does not count
    lm = torch.ones(2, CFG.max_leaves, dtype=torch.bool)
    lm[1, 0] = False
    assert earliest_violation(bad, leaf_mask=lm[:, None])[1, 0] == J
    # a leaf held since before the chunk (preserved at 0..2) and lost at boundary 3 (segment 2):
    # preserve alone marks it held, no establish event is needed
    held = {k: v.clone() for k, v in clean.items()}
    held["preserve"][0, 2, :3, 1] = big
    assert earliest_violation(held)[0, 2] == 2
    held["preserve"][0, 2, 3:, 1] = big  # preserved to the end: no violation
    assert earliest_violation(held)[0, 2] == J
    ph = {n: CFG_PHASES.index(n) for n in ("transport", "align", "release", "approach")}

    def with_phases(d, b, k, seq):
        d["phase"][b, k] = -big
        for m, name in enumerate(seq):
            d["phase"][b, k, m, ph[name]] = big

    # grasp dropped while transporting (lost between boundaries 3 and 4: segment 3) ...
    drop = {k: v.clone() for k, v in clean.items()}
    drop["grasp"][0, 0, :4] = big
    with_phases(drop, 0, 0, ["transport"] * 4 + ["approach"])
    assert earliest_violation(drop)[0, 0] == 3
    # ... but opening the gripper into release after align is the intended release
    with_phases(drop, 0, 0, ["transport", "transport", "align", "align", "release"])
    assert earliest_violation(drop)[0, 0] == J
    # a fixture flip that does not establish its leaf is a violation (segment 1) ...
    fx = {k: v.clone() for k, v in clean.items()}
    fx["fixture_state"][1, 1, :2, 0] = big  # open at 0, 1; closed from 2 on
    assert earliest_violation(fx)[1, 1] == 1
    # ... and progress when the same flip establishes the leaf (a "close the drawer" leaf)
    fx["establish"][1, 1, 2, 0] = big
    fx["preserve"][1, 1, 3:, 0] = big
    assert earliest_violation(fx)[1, 1] == J
    # uncertainty enters the score: the same semantics with another u_k score differently
    f = sel.features(heads, s.uncertainty)
    assert f.shape[-1] == sel.mlp[0].normalized_shape[0]
    with torch.no_grad():
        assert not torch.allclose(sel.mlp(f), sel.mlp(sel.features(heads, 1 - s.uncertainty)))


def test_instruction_vocabulary_and_encoder():
    vocab = InstructionVocabulary.from_instructions(["Put the bowl on the plate", "open the top drawer of the cabinet"])
    assert vocab.words[:3] == ("<pad>", "<unk>", "<cls>") and "drawer" in vocab.words
    ids, mask = vocab.encode(["put the bowl in the basket", "open"], max_tokens=8)
    assert ids.shape == (2, 8) and mask.dtype == torch.bool
    assert ids[0, 0] == 2 and ids[0, 6] == 1  # CLS first; 'basket' unknown
    assert mask[1].sum() == 2
    enc = InstructionEncoder(CFG.instruction, D).eval()
    out = enc(ids, mask)
    assert out.shape == (2, 8, D)
    ids2 = ids.clone()
    ids2[1, 4] = 7  # change a padded position: the real tokens must not move
    torch.testing.assert_close(enc(ids2, mask)[1, :2], out[1, :2])


def test_fm_sampler_matches_reference_euler_loop():
    """The cached sampler integrates exactly the velocity field of ``forward``."""
    fm = _fm()
    cond, cmask = torch.randn(2, 7, D), torch.tensor([[1] * 7, [1] * 4 + [0] * 3], dtype=torch.bool)
    seeds = torch.tensor([[1, 2], [3, 4]])
    prefix, pmask = torch.randn(2, H, A), torch.zeros(2, H, dtype=torch.bool)
    pmask[:, :2] = True
    fast = fm.sample(cond, cmask, 2, steps=3, seeds=seeds, prefix=prefix, prefix_mask=pmask)
    a = candidate_noise(seeds, (H, A)).flatten(0, 1)
    c2, m2 = cond.repeat_interleave(2, 0), cmask.repeat_interleave(2, 0)
    anchor, pin = prefix.repeat_interleave(2, 0), pmask.repeat_interleave(2, 0)
    a = torch.where(pin[..., None], anchor, a)
    with torch.no_grad():
        for i in range(3):
            a = a + fm(a, torch.full((4,), i / 3), c2, m2, pin) / 3
            a = torch.where(pin[..., None], anchor, a)
    torch.testing.assert_close(fast.flatten(0, 1), a, atol=1e-5, rtol=1e-5)
