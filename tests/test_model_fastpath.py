"""The training step's fast paths compute the function they replaced (issue 11's step-time target).

* ``WorldModel.forward`` builds the future frames' states (the dynamics' stop-gradient target) under
  ``no_grad``: outputs, every parameter gradient and the random stream equal the single pass over
  all frames (``frame_states`` without ``grad_frames``), with mask proposals and their dropouts on.
* ``EntityIteration.cross_attend`` reads the tokens without projecting them to keys/values: equal
  to the standard cross-attention over ``norm_kv(tokens)`` it replaced.
* ``RoleBinder`` binds roles in batches: equal to eq. (binding) role by role (the loop it replaced).
* ``GatedStateDynamics`` hoists the context keys/values and fuses gate + update: equal to the
  step-by-step rollout it replaced (typed roles and untyped slots, with and without instruction).
* ``make_optimizer``'s fused AdamW takes the steps the per-tensor AdamW takes.
"""

import dataclasses
import importlib.util
from pathlib import Path

import pytest
import torch
from einops import rearrange, repeat

from srwm.model.config import cpu_config, paper_config
from srwm.model.dynamics import GatedStateDynamics
from srwm.model.entities import GEOM_PER_VIEW, EntityIteration, SoftEntities
from srwm.model.factory import build_model
from srwm.inputs import random_inputs
from srwm.model.losses import srwm_objective
from srwm.model.roles import RoleBinder
from srwm.train.config import TrainConfig
from srwm.train.loop import make_optimizer

_spec = importlib.util.spec_from_file_location("train_step_bench", Path(__file__).parents[1] / "bench" / "train_step.py")
_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_bench)
labels_like_windows = _bench.labels_like_windows  # every label key and shape the training windows produce

torch.set_num_threads(1)


def close(x: torch.Tensor, y: torch.Tensor, name: str = "", rel: float = 1e-4, scale: float | None = None) -> None:
    """Equal up to float rounding: max |x - y| within ``rel`` of the largest |y| (or of ``scale``:
    gradients are compared against the largest gradient of the model, since a gradient that is
    zero in exact arithmetic is rounding noise of its inputs' scale). Batched and looped matmuls
    round differently; an element-wise rtol fails on near-zero entries of a large tensor."""
    assert x.shape == y.shape, (name, x.shape, y.shape)
    err, scale = (x - y).abs().max().item(), y.abs().max().item() if scale is None else scale
    assert err <= rel * scale + 1e-6, f"{name}: max |diff| {err:.3g} vs max |ref| {scale:.3g}"


def _step(model, inputs, labels, single_pass: bool):
    """One training forward + backward from a fixed seed -> (outputs, grads, next random draw)."""
    if single_pass:  # the reference: every frame in one pass with a graph
        fs = type(model).frame_states.__get__(model)
        model.frame_states = lambda *a, grad_frames=None, **k: fs(*a, **k)
    model.zero_grad(set_to_none=True)
    torch.manual_seed(123)
    out = model(inputs)
    total, terms = srwm_objective(out, labels, role_names=getattr(model, "role_names", None))
    total.backward()
    after = torch.rand(4)
    if single_pass:
        del model.frame_states
    flat = {}
    for k, v in out.items():
        for kk, vv in (v.items() if isinstance(v, dict) else [("", v)]):
            flat[f"{k}.{kk}"] = vv.detach()
    flat.update({f"term.{k}": v.detach() for k, v in terms.items()})
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return flat, grads, after


@pytest.mark.parametrize("variant", ["srwm", "ladder_target_goal_relation", "ladder_slots_instruction"])
def test_no_graph_targets_give_the_single_pass_outputs_and_gradients(variant):
    cfg = dataclasses.replace(cpu_config(), history=3)  # 3 history frames: the phase role's window spans 2 earlier frames
    torch.manual_seed(0)
    model = build_model(cfg, variant).train()
    inputs = random_inputs(cfg, 2, seed=1, num_negatives=2, num_proposals=3)  # proposals: the prior and its 3 dropouts
    labels = labels_like_windows(cfg, 2, 2)
    fast, fast_g, fast_rng = _step(model, inputs, labels, single_pass=False)
    ref, ref_g, ref_rng = _step(model, inputs, labels, single_pass=True)
    assert fast.keys() == ref.keys() and fast_g.keys() == ref_g.keys()
    assert "entities.iterations.0.cross.to_kv.weight" in fast_g  # the entity encoder is still trained
    for k in ref:
        close(fast[k], ref[k], k)
    top = max(g.abs().max().item() for g in ref_g.values())
    for k in ref_g:
        close(fast_g[k], ref_g[k], k, scale=top)
    assert torch.equal(fast_rng, ref_rng)  # the dropouts drew the same random numbers, in the same order
    assert fast["dyn_target."].grad_fn is None


# ---- EntityIteration: the projected cross-attention it replaced -----------------------------------
@pytest.mark.parametrize("preset", [cpu_config, paper_config])
@pytest.mark.parametrize("with_bias", [False, True])
def test_unprojected_cross_attention_is_attention_over_the_normed_tokens(preset, with_bias):
    cfg = preset()
    d, heads, g = cfg.d_model, cfg.entity.heads, torch.Generator().manual_seed(3)
    torch.manual_seed(0)
    it = EntityIteration(d, heads, cfg.entity.mlp_ratio)
    with torch.no_grad():  # non-trivial affine parts and biases, which the folded form must account for
        for name, p in it.named_parameters():
            if name.startswith("norm_kv") or name.endswith("bias"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.5 + (1.0 if name == "norm_kv.weight" else 0.0))
    q, tokens = torch.randn(3, 6, d, generator=g), 2 + 3 * torch.randn(3, 40, d, generator=g)
    bias = torch.randn(3, 1, 6, 40, generator=g) if with_bias else None
    got, w_got = it.cross_attend(it.norm_q(q), it.normalize(tokens), bias, return_weights=True)
    ref, w_ref = it.cross(it.norm_q(q), it.norm_kv(tokens), bias=bias, return_weights=True)
    close(got, ref, "out")
    close(w_got, w_ref, "weights")
    assert it.cross_attend(it.norm_q(q), it.normalize(tokens), bias)[1] is None
    params = [p for _, p in it.named_parameters()]
    ga = torch.autograd.grad(got.square().sum(), params, allow_unused=True)
    gb = torch.autograd.grad(ref.square().sum(), params, allow_unused=True)
    top = max(y.abs().max().item() for y in gb if y is not None)
    inner = it.cross.to_q.out_features
    for (name, _), x_, y_ in zip(it.named_parameters(), ga, gb):
        if y_ is None:
            assert x_ is None, name
            continue
        if name == "cross.to_kv.bias":  # the key bias shifts every logit of a query alike: no effect, no gradient
            close(x_[inner:], y_[inner:], name, scale=top)
            close(x_[:inner], torch.zeros(inner), name, scale=top)
            close(y_[:inner], torch.zeros(inner), name, scale=top)
            continue
        close(x_, y_, name, scale=top)


# ---- RoleBinder: the role-by-role eq. (binding) it replaced --------------------------------------
def _reference_roles(m: RoleBinder, ents, proprio, instr, imask, leaves, leaf_mask, frame_ctx):
    b, t = proprio.shape[:2]
    flat = ents.map(lambda x: rearrange(x, "b t n d -> (b t) n d"))
    e = m.norm_e(flat.vector)
    k, v, geom, att = m.to_k(e), m.to_v(e), flat.geometry, flat.attention

    def bind(role, q):
        logits = torch.einsum("nkd,nd->nk", k, q) * m.dim**-0.5 + geom @ m.geom_bias[role]
        w = logits.softmax(-1)
        z = torch.einsum("nk,nkd->nd", w, v) + m.out[role](q)
        z = z if m.state_norm is None else m.state_norm[role](z)
        return z, w, torch.einsum("nk,nkg->ng", w, geom), torch.einsum("nk,nki->ni", w, att)

    out = {}
    if "gripper" in m.roles:
        out["gripper"] = bind("gripper", m.base["gripper"] + m.proprio(rearrange(proprio, "b t s -> (b t) s")))
    for r in ("target", "goal"):
        if r in m.roles:
            pooled = getattr(m, f"{r}_pool")(instr, imask)[:, 0]
            q = repeat(m.base[r] + getattr(m, f"{r}_query")(pooled), "b d -> (b t) d", t=t)
            qf = m.leaf_frame(m.leaf_norm(frame_ctx + pooled[:, None]))
            lg = torch.einsum("btd,bld->btl", qf, m.leaf_key(leaves)) * m.dim**-0.5
            lg = lg.masked_fill(~leaf_mask[:, None], float("-inf"))
            leaf = torch.einsum("btl,bld->btd", lg.softmax(-1), leaves)
            out[r] = bind(r, q + rearrange(m.leaf_out[r](leaf), "b t d -> (b t) d"))
    zero_d, zero_g = k.new_zeros(k.shape[0], m.dim), k.new_zeros(k.shape[0], geom.shape[-1])
    zg, gg = (out["gripper"][0], out["gripper"][2]) if "gripper" in out else (zero_d, zero_g)
    zt, gt = out["target"][0], out["target"][2]
    zo, go = out["goal"][0], out["goal"][2]
    if "relation" in m.roles:
        feats = torch.cat([zg * zt, zt * zo, zg - zt, zt - zo, gg - gt, gt - go], dim=-1)
        feats = feats if m.relation_norm is None else m.relation_norm(feats)
        out["relation"] = bind("relation", m.base["relation"] + m.relation_query(feats))
    if "phase" in m.roles:
        hist = rearrange(torch.stack([out[r][0] for r in m.roles if r != "phase"], 1), "(b t) r d -> b t r d", b=b)
        out["phase"] = bind("phase", rearrange(m.phase_query(m._phase_history(hist)), "b t d -> (b t) d") + m.base["phase"])
    return [rearrange(torch.stack([out[r][i] for r in m.roles], 1), "(b t) r d -> b t r d", b=b) for i in range(4)]


@pytest.mark.parametrize("preset", [cpu_config, paper_config])
@pytest.mark.parametrize("roles", [("gripper", "target", "goal", "relation", "phase"), ("target", "goal", "relation"), ("target", "goal")])
def test_batched_binding_is_eq_binding_role_by_role(preset, roles):
    cfg = preset()
    d, v, g = cfg.d_model, cfg.backbone.num_views, torch.Generator().manual_seed(0)
    p = cfg.patches_per_view
    b, t, n = 2, 4, cfg.entity.num_entities
    torch.manual_seed(0)
    de = d + GEOM_PER_VIEW * v + cfg.entity.motion_dim + 1
    m = RoleBinder(d, de, GEOM_PER_VIEW * v, cfg.state_dim, cfg.entity.heads, cfg.history, roles, norm_states=True)
    with torch.no_grad():  # the leaf readout starts at zero; give it weight so it is exercised
        for lin in m.leaf_out.values():
            lin.weight.normal_(std=0.1)
    ents = SoftEntities(torch.randn(b, t, n, d, generator=g), torch.rand(b, t, n, GEOM_PER_VIEW * v, generator=g),
                        torch.randn(b, t, n, cfg.entity.motion_dim, generator=g), torch.rand(b, t, n, 1, generator=g),
                        torch.rand(b, t, n, v * p, generator=g).softmax(-1))
    proprio, instr = torch.randn(b, t, cfg.state_dim, generator=g), torch.randn(b, 7, d, generator=g)
    imask = torch.tensor([[True] * 7, [True] * 4 + [False] * 3])
    leaves, frame_ctx = torch.randn(b, cfg.max_leaves, d, generator=g), torch.randn(b, t, d, generator=g)
    leaf_mask = torch.tensor([[True, True, False, False], [True, False, False, False]])
    got = m(ents, proprio, instr, imask, leaves, leaf_mask, frame_ctx)
    ref = _reference_roles(m, ents, proprio, instr, imask, leaves, leaf_mask, frame_ctx)
    for name, x, y in zip(("tokens", "binding", "geometry", "patch_attention"), (got.tokens, got.binding, got.geometry, got.patch_attention), ref):
        close(x, y, name)
    # and the same gradients
    w = torch.randn(got.tokens.shape, generator=g)
    ga = torch.autograd.grad((got.tokens * w).sum() + got.patch_attention.sum(), list(m.parameters()), allow_unused=True)
    gb = torch.autograd.grad((ref[0] * w).sum() + ref[3].sum(), list(m.parameters()), allow_unused=True)
    top = max(y.abs().max().item() for y in gb if y is not None)
    for (name, _), x, y in zip(m.named_parameters(), ga, gb):
        assert (x is None) == (y is None), name
        if x is not None:
            close(x, y, name, scale=top)


# ---- GatedStateDynamics: the step-by-step rollout it replaced ------------------------------------
def _reference_rollout(m: GatedStateDynamics, z, act, instr, imask):
    states, gates = [], []
    for j in range(act.shape[1]):
        a = act[:, j : j + 1]
        ctx, cmask = a, None
        if instr is not None:
            ctx = torch.cat([a, instr], 1)
            cmask = torch.cat([torch.ones(z.shape[0], 1, dtype=torch.bool), imask], 1)
        h = z + m.type_embed if m.typed else z
        for blk in m.blocks:
            h = blk(h, context=ctx, context_mask=cmask)
        h = m.norm(h)
        gate = torch.sigmoid(m.gate(h))
        z = z + gate * m.delta(h)
        states.append(z)
        gates.append(gate)
    return torch.stack(states, 1), torch.stack(gates, 1)


@pytest.mark.parametrize("preset", [cpu_config, paper_config])
@pytest.mark.parametrize("typed", [True, False])
@pytest.mark.parametrize("with_instruction", [True, False])
def test_hoisted_dynamics_is_the_step_by_step_rollout(preset, typed, with_instruction):
    cfg = preset()
    d, s, j, g = cfg.d_model, 5, cfg.num_segments, torch.Generator().manual_seed(1)
    torch.manual_seed(0)
    m = GatedStateDynamics(cfg.dynamics, d, s if typed else None)
    z0, act = torch.randn(3, s, d, generator=g), torch.randn(3, j, d, generator=g)
    instr = torch.randn(3, 6, d, generator=g) if with_instruction else None
    imask = torch.tensor([[True] * 6, [True] * 3 + [False] * 3, [True] + [False] * 5]) if with_instruction else None
    out = m(z0, act, instr, imask)
    ref_states, ref_gates = _reference_rollout(m, z0, act, instr, imask)
    close(out.states, ref_states)
    close(out.gates, ref_gates)
    ga = torch.autograd.grad(out.states.square().sum(), list(m.parameters()))
    gb = torch.autograd.grad(ref_states.square().sum(), list(m.parameters()))
    top = max(y.abs().max().item() for y in gb)
    for (name, _), x, y in zip(m.named_parameters(), ga, gb):
        close(x, y, name, scale=top)


# ---- the trainer's optimiser ---------------------------------------------------------------------
def test_fused_adamw_takes_the_per_tensor_steps():
    def run(fused: bool):
        torch.manual_seed(0)
        model = build_model("cpu", "lewm_fm")
        opt = make_optimizer(model, TrainConfig())
        if not fused:
            for group in opt.param_groups:
                group["fused"] = None
        g = torch.Generator().manual_seed(2)
        for _ in range(3):
            for p in model.parameters():
                p.grad = torch.randn(p.shape, generator=g)
            opt.step()
        return opt.param_groups[0]["fused"], [p.detach().clone() for p in model.parameters()]

    flag, fused = run(True)
    assert flag is True
    _, plain = run(False)
    for x, y in zip(fused, plain):
        close(x, y, rel=1e-5)
