"""Whole-model tests for SR-WM and every baseline / ladder variant (CPU, tiny config)."""

import dataclasses

import pytest
import torch

from srwm.model.config import ModelConfig, cpu_config, get_config
from srwm.model.factory import VARIANTS, build_model
from srwm.model.flow_matching import default_seeds
from srwm.inputs import ModelInputs, random_inputs
from srwm.model.losses import TERMS, LossWeights, srwm_objective

torch.set_num_threads(1)


def _cfg():
    cfg = cpu_config()
    # deterministic entity encoder for the gradient check (dropouts are tested on the bare module)
    return dataclasses.replace(cfg, entity=dataclasses.replace(cfg.entity, drop_proposal_set=0.0, drop_proposal=0.0, drop_bias=0.0))


CFG = _cfg()
B, J, H, A = 2, CFG.num_segments, CFG.chunk_len, CFG.action_dim
STATE_TOKENS = {
    "srwm": 5, "ladder_full": 5, "lewm_fm": 1, "instance_slots_fm": CFG.entity.num_entities,
    "ladder_slots": 5, "ladder_slots_instruction": 6, "ladder_target_goal": 2, "ladder_target_goal_relation": 3,
}


def _tensors(obj, prefix=""):
    if torch.is_tensor(obj):
        if obj.is_floating_point():
            yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _tensors(v, f"{prefix}.{k}")


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_training_forward_shapes(variant):
    torch.manual_seed(0)
    model = build_model(CFG, variant).train()
    out = model(random_inputs(CFG, B))
    s, d, db, t = STATE_TOKENS[variant], CFG.d_model, CFG.backbone.embed_dim, CFG.history
    assert out["lewm_pred"].shape == (B, t + J - 1, db)
    assert out["lewm_latents"].shape == (B, t + J, db)
    assert out["dyn_pred"].shape == (B, J, s, d) and out["dyn_target"].shape == (B, J, s, d)
    assert out["score_pos"].shape == (B,) and out["score_neg"].shape == (B, 2)
    assert out["fm_velocity"].shape == (B, H, A) and out["fm_target"].shape == (B, H, A)
    assert out["fm_act_mask"].shape == (B, H) and out["fm_suffix_mask"].shape == (B, H)
    # a row is either plain FM or suffix inpainting, never both
    assert torch.all(out["fm_act_mask"] * out["fm_suffix_mask"] == 0)
    assert out["heads"]["phase"].shape == (B, J + 1, CFG.num_phases)
    assert out["heads"]["establish"].shape == (B, J + 1, CFG.max_leaves)
    if variant in ("srwm", "ladder_full", "ladder_target_goal", "ladder_target_goal_relation"):
        n = CFG.entity.num_entities
        assert out["binding"].shape == (B, s, n)
        assert out["role_patch_attention"].shape == (B, s, CFG.backbone.num_views * CFG.patches_per_view)
        assert out["gates"].shape == (B, J, s, d)
    for name, x in _tensors(out):
        assert torch.isfinite(x).all(), name


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_replan_shapes(variant):
    torch.manual_seed(0)
    model = build_model(CFG, variant).eval()
    inp = random_inputs(CFG, B, training=False)
    enc = model.encode(inp)
    assert enc.z.shape == (B, STATE_TOKENS[variant], CFG.d_model)
    cands = model.generate(enc, 4)
    assert cands.shape == (B, 4, H, A)
    sel, heads, states = model.score(enc, cands)
    assert states.shape == (B, 4, J + 1, STATE_TOKENS[variant], CFG.d_model)
    assert torch.equal(states[:, :, 0], enc.z[:, None].expand(-1, 4, -1, -1))
    assert sel.scores.shape == (B, 4) and sel.uncertainty.shape == (B, 4)
    assert sel.violation_segment.shape == (B, 4)
    assert bool(((sel.violation_segment >= 0) & (sel.violation_segment <= J)).all())
    assert heads["phase_valid"].shape == (B, 4, J)
    out = model.replan(inp, 4)
    assert out["chunk"].shape == (B, H, A)
    assert torch.equal(out["chunk"], out["candidates"][torch.arange(B), out["selection"].best])
    # repair from the predicted violation keeps the prefix exactly
    jstar = torch.tensor([2, 1])
    rep = model.repair(enc, out["chunk"], jstar, num_candidates=2)
    for b in range(B):
        keep = jstar[b] * CFG.segment_len
        assert torch.equal(rep[b, :, :keep], out["chunk"][b, :keep].expand(2, -1, -1))


def _break_zero_init(model):
    """AdaLN-zero and zero gates make some gradients exactly zero at init; perturb them."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if ".ada." in name or "final_ada" in name or "instruction_type" in name or "leaf_out" in name:
                p.normal_(0, 0.02)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_gradients_reach_every_trainable_parameter(variant):
    torch.manual_seed(0)
    model = build_model(CFG, variant).train()
    inp = random_inputs(CFG, B)
    out = model(inp, repair_prob=0.5)
    total = sum(x.sum() for _, x in _tensors(out))
    total.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    model.zero_grad(set_to_none=True)
    _break_zero_init(model)
    out = model(inp, repair_prob=0.5)
    sum(x.sum() for _, x in _tensors(out)).backward()
    dead = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert not dead, dead


def test_srwm_objective_backward_on_model_outputs():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").train()
    out = model(random_inputs(CFG, B))
    L, F_ = CFG.max_leaves, CFG.max_fixtures
    labels = {
        "contact": torch.randint(0, 2, (B, J)).float(), "grasp": torch.randint(0, 2, (B, J)).float(),
        "establish": torch.randint(0, 2, (B, J, L)).float(), "mask.establish": torch.rand(B, J, L) > 0.5,
        "preserve": torch.randint(0, 2, (B, J, L)).float(), "conjunction": torch.randint(0, 2, (B, J)).float(),
        "phase": torch.randint(0, CFG.num_phases, (B, J)), "phase_valid": torch.ones(B, J),
        "fixture_state": torch.randint(0, 2, (B, J, F_)).float(), "fixture_joint": torch.randn(B, J, F_),
        "target_patch": torch.softmax(torch.randn(B, 2 * CFG.patches_per_view), -1),
        "target_center": torch.rand(B, 2, 2),
        "goal_patch": torch.softmax(torch.randn(B, 2 * CFG.patches_per_view), -1),
        "goal_center": torch.rand(B, 2, 2),
    }
    total, terms = srwm_objective(out, labels, role_names=model.role_names)
    eleven = {"lewm", "role", "dyn", "contact", "predicate", "preserve", "phase", "fixture", "act", "shuf", "suffix"}
    assert set(TERMS) == eleven and set(terms) == eleven | {"group.rep", "group.sem", "group.policy"}
    for k, v in terms.items():
        assert torch.isfinite(v) and v.dim() == 0, k
    assert terms["role"] > 0 and terms["contact"] > 0
    # eq. (total-loss): L = l_rep L_rep + l_sem L_sem + l_policy L_policy, each group a weighted sum of its terms
    w = LossWeights(rep=0.5, sem=2.0, policy=3.0, dyn=0.25, phase=0.0)
    t2, g = srwm_objective(out, labels, w, role_names=model.role_names)
    rep = g["lewm"] + g["role"] + 0.25 * g["dyn"]
    sem = g["contact"] + g["predicate"] + g["preserve"] + g["fixture"]
    pol = g["act"] + g["shuf"] + g["suffix"]
    torch.testing.assert_close(g["group.rep"], rep)
    torch.testing.assert_close(g["group.sem"], sem)
    torch.testing.assert_close(t2, 0.5 * rep + 2.0 * sem + 3.0 * pol)
    torch.testing.assert_close(total, terms["group.rep"] + terms["group.sem"] + terms["group.policy"])
    total.backward()
    assert model.binder.to_k.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_instruction_reaches_the_fm_head_of_every_variant_and_the_state_only_where_it_should(variant):
    """Table 5 holds the FM / selector structure fixed: every variant's generator reads the
    instruction; only role binding and the "+ instruction" slot rung put it into the state."""
    torch.manual_seed(0)
    model = build_model(CFG, variant).eval()
    inp = random_inputs(CFG, B, training=False)
    other = dataclasses.replace(inp, instruction_ids=inp.instruction_ids.flip(0), instruction_mask=inp.instruction_mask.flip(0))
    a, b = model.encode(inp), model.encode(other)
    seeds = default_seeds(B, 2)
    assert not torch.allclose(model.generate(a, 2, seeds=seeds), model.generate(b, 2, seeds=seeds))
    state_reads_instruction = variant not in ("lewm_fm", "instance_slots_fm", "ladder_slots")
    assert torch.equal(a.z, b.z) != state_reads_instruction


def test_model_encode_lambda_zero_equals_no_proposals():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").eval()
    inp = random_inputs(CFG, B, training=False)
    no_prop = dataclasses.replace(inp, proposals=None, proposal_mask=None)
    a = model.encode(inp, lambda_seg=0.0)
    b = model.encode(no_prop)
    assert torch.equal(a.z, b.z) and torch.equal(a.cond, b.cond)
    c = model.encode(inp, lambda_seg=10.0)
    assert not torch.allclose(c.z, b.z)


def test_generation_reproducible_from_seeds_through_the_model():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").eval()
    enc = model.encode(random_inputs(CFG, B, training=False))
    seeds = default_seeds(B, 4, base_seed=123)
    a = model.generate(enc, 4, seeds=seeds)
    assert torch.equal(a, model.generate(enc, 4, seeds=seeds))
    assert not torch.allclose(a, model.generate(enc, 4, seeds=seeds + 1000))


def test_features_dict_adapter():
    inp = random_inputs(CFG, B)
    d = {
        "observation.images.image": inp.images[:, :, 0], "observation.images.image2": inp.images[:, :, 1],
        "observation.state": inp.state, "instruction_ids": inp.instruction_ids,
        "instruction_mask": inp.instruction_mask, "action": inp.actions,
        "future.observation.images.image": inp.future_images[:, :, 0],
        "future.observation.images.image2": inp.future_images[:, :, 1],
    }
    m = ModelInputs.from_features(d)
    assert torch.equal(m.images, inp.images) and torch.equal(m.future_images, inp.future_images)
    assert m.negative_actions is None


def test_configs():
    paper, cpu = get_config("paper"), get_config("cpu")
    assert paper.backbone.embed_dim == 192 and paper.backbone.encoder_depth == 12  # ViT-Tiny
    assert ModelConfig.from_dict(cpu.to_dict()) == cpu
    with pytest.raises(ValueError, match="whole number"):
        ModelConfig.from_dict({"chunk_len": 10, "num_segments": 4})
    # the time base is one key of a saved config; configs saved before it (chunk_len / num_segments) read the same
    assert cpu.to_dict()["time_base"] == {"chunk": 16, "segments": 4, "control_hz": 20, "stride": 1}
    assert "chunk_len" not in cpu.to_dict()
    legacy = {k: v for k, v in cpu.to_dict().items() if k != "time_base"} | {"chunk_len": 16, "num_segments": 4}
    assert ModelConfig.from_dict(legacy) == cpu
    with pytest.raises(ValueError, match="both"):
        ModelConfig.from_dict(legacy | {"time_base": cpu.to_dict()["time_base"]})
    with pytest.raises(ValueError):  # fixture labels are per goal leaf
        ModelConfig(max_fixtures=3)
    with pytest.raises(KeyError):
        build_model(cpu, "nope")


def test_model_matches_the_label_schema():
    """The model's phase vocabulary and head sizes are the dataset schema's (DESIGN §5)."""
    from srwm.datasets import schema
    from srwm.model.config import PHASES

    assert PHASES == schema.PHASES
    for cfg in (get_config("paper"), get_config("cpu")):
        assert cfg.num_phases >= len(schema.PHASES)
        assert cfg.max_leaves == cfg.max_fixtures == schema.MAX_LEAVES
        assert (cfg.state_dim, cfg.action_dim) == (schema.STATE_DIM, schema.ACTION_DIM)


def test_summary_cli_counts_modules_and_compares_with_table7(capsys):
    from srwm.model import summary

    assert summary.main(["--config", "cpu", "--variant", "srwm", "--variant", "lewm_fm"]) == 0
    out = capsys.readouterr().out
    assert "## srwm" in out and "## lewm_fm" in out and "world only" in out and "backbone.encoder" in out
    text = summary.summarize("paper", ["srwm", "lewm_fm"])
    assert "vs paper Table 7" in text and "45.400M" in text
    srwm_total = build_model(get_config("paper"), "srwm")
    n = sum(p.numel() for p in srwm_total.parameters())
    assert f"{n / 1e6:8.3f}M" in text


def test_replan_scores_its_candidates_and_repair_keeps_the_prefix():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").eval()
    inp = random_inputs(CFG, B, training=False)
    out = model.replan(inp, 4)
    assert out["chunk"].shape == (B, H, A)
    assert torch.equal(out["chunk"], out["candidates"][torch.arange(B), out["selection"].best])
    enc = model.encode(inp)
    jstar = torch.tensor([1, 2])  # one row per batch element (B = 2)
    with torch.no_grad():
        rep = model.repair(enc, out["chunk"], jstar, 1)[:, 0]
    for b in range(B):
        keep = int(jstar[b]) * CFG.segment_len
        assert torch.equal(rep[b, :keep], out["chunk"][b, :keep])  # the prefix before j* stays pinned
        assert not torch.allclose(rep[b, keep:], out["chunk"][b, keep:])


def test_a_few_optimizer_steps_reduce_the_objective():
    torch.manual_seed(0)
    model = build_model(CFG, "srwm").train()
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    inp = random_inputs(CFG, 4, num_negatives=1)
    labels = {"contact": torch.ones(4, J), "grasp": torch.zeros(4, J), "phase": torch.full((4, J), 2), "phase_valid": torch.ones(4, J)}
    losses = []
    for _ in range(8):
        torch.manual_seed(1)  # same tau / noise / repair rows every step: a fixed objective
        total, terms = srwm_objective(model(inp), labels, role_names=model.role_names)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append((float(total.detach()), float(terms["contact"].detach()), float(terms["phase"].detach())))
    assert losses[-1][0] < losses[0][0]
    assert losses[-1][1] < losses[0][1] and losses[-1][2] < losses[0][2]
