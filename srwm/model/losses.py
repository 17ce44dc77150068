"""The eleven training losses of the appendix "Training Objectives", as plain functions with masks.

Masks are 1 where a label is defined; masked-out entries contribute nothing to
the value *or* the gradient (their predictions and targets are replaced by safe
constants before any arithmetic, so NaN/inf padding is harmless). Each loss is
a masked mean: sum(mask * loss) / max(sum(mask), 1).

``srwm_objective`` groups them as eq. (total-loss):
L = lambda_rep L_rep + lambda_sem L_sem + lambda_policy L_policy, with
L_rep = lambda_LeWM L_LeWM + lambda_role L_role + lambda_dyn L_dyn,
L_sem = lambda_contact L_contact + lambda_pred L_predicate + lambda_pres L_preserve
+ lambda_phase L_phase + lambda_fixture L_fixture,
L_policy = lambda_act L_act + lambda_shuf L_shuf + lambda_repair L_suffix
(the appendix form is the group weights at 1). ``TABLE4_VARIANTS`` are the
Table 4 training variants as weight switches.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType

import torch
import torch.nn.functional as F
from einops import rearrange


# ---------------------------------------------------------------------------------------------
# helpers
def _mask_like(mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    if mask is None:
        return torch.ones(like.shape, dtype=torch.bool, device=like.device)
    m = mask.bool()
    while m.dim() < like.dim():
        m = m[..., None]
    return m.expand_as(like)


def _safe(x: torch.Tensor, keep: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
    """Replace masked-out entries so they cannot produce NaN in value or gradient."""
    return torch.where(keep, x, torch.full_like(x, fill))


def masked_mean(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """sum(mask * values) / max(sum(mask), 1), with masked entries zeroed (not multiplied)."""
    if mask is None:
        return values.mean()
    keep = mask.bool()
    return _safe(values, keep).sum() / keep.sum().clamp_min(1)


def masked_bce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    keep = _mask_like(mask, logits)
    l = F.binary_cross_entropy_with_logits(_safe(logits, keep), _safe(target.float(), keep), reduction="none")
    return masked_mean(l, keep)


def masked_smooth_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    keep = _mask_like(mask, pred)
    return masked_mean(F.smooth_l1_loss(_safe(pred, keep), _safe(target.float(), keep), reduction="none"), keep)


# ---------------------------------------------------------------------------------------------
# 1. retained LeWM objective
def sigreg(
    embeddings: torch.Tensor,
    num_projections: int = 1024,
    knots: int = 17,
    t_max: float = 3.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """SIGReg (LeJEPA / LeWM): Epps-Pulley statistic of random 1-D projections against N(0, 1).

    embeddings: (N, D) or (T, N, D) (one test per leading index, averaged). For each
    unit direction a, T_EP = N * int w(t) |phi_N(t) - exp(-t^2/2)|^2 dt with the
    Gaussian window w(t) = exp(-t^2/2), trapezoid rule on [0, t_max] (the integrand
    is even in t; constant factors only rescale lambda_SIG).
    """
    x = embeddings if embeddings.dim() == 3 else embeddings[None]
    d = x.shape[-1]
    a = torch.randn(d, num_projections, generator=generator, device="cpu").to(x.device, x.dtype)
    a = a / a.norm(dim=0, keepdim=True)
    t = torch.linspace(0, t_max, knots, device=x.device, dtype=x.dtype)
    dt = t_max / (knots - 1)
    w = torch.full((knots,), 2 * dt, device=x.device, dtype=x.dtype)
    w[[0, -1]] = dt
    window = torch.exp(-t.square() / 2)
    proj = (x @ a)[..., None] * t  # (T, N, M, knots)
    err = (proj.cos().mean(-3) - window).square() + proj.sin().mean(-3).square()
    stat = (err @ (w * window)) * x.shape[-2]  # (T, M)
    return stat.mean()


def lewm_loss(pred, target, latents, lambda_sig: float = 0.09, mask=None, num_projections: int = 1024, generator=None, sigreg_fn=None):
    """L_LeWM = MSE(pred, target) + lambda_SIG * SIGReg(latents per time step).

    Defaults are LeWM's training config: lambda_SIG = 0.09, 1024 projections, 17 knots.

    pred, target: (B, T', D); latents: (B, T, D); mask: (B, T') over predicted steps.
    sigreg_fn: optional callable (T, B, D) -> scalar replacing the local ``sigreg`` (the
    trainer passes the global, all-rank version, ``srwm.train.sigreg_dist``).
    """
    keep = _mask_like(None if mask is None else mask[..., None], pred)
    mse = masked_mean(F.mse_loss(_safe(pred, keep), _safe(target, keep), reduction="none"), keep)
    if lambda_sig == 0.0:
        return mse
    per_step = rearrange(latents, "b t d -> t b d")
    reg = sigreg_fn(per_step) if sigreg_fn is not None else sigreg(per_step, num_projections, generator=generator)
    return mse + lambda_sig * reg


# 2. role binding
def role_binding_loss(patch_attention, target_distribution, geometry, target_geometry, mask, beta_geo: float = 1.0, eps: float = 1e-8):
    """sum_r m_r [CE(b_bar_r, b_r) + beta_geo SmoothL1(g_bar_r, g_r)].

    Binding is supervised at the patch level: b_r is the role's patch attention
    sum_n b_{r,n} alpha_{n,i} (entity order is not an identity, so there is no fixed
    entity index to put a target on), b_bar_r the rendered footprint or box
    distribution. With a soft b_bar_r the CE is minimised by the equally spread
    attention, which is the entropy control of distributed goal regions.
    patch_attention, target_distribution: (B, R, P) (rows sum to 1; targets may be soft);
    geometry, target_geometry: (B, R, G); mask: (B, R).
    """
    keep = mask.bool()
    ce = -(_safe(target_distribution, keep[..., None]) * _safe(patch_attention, keep[..., None], 1.0).clamp_min(eps).log()).sum(-1)
    geo = F.smooth_l1_loss(
        _safe(geometry, keep[..., None]), _safe(target_geometry, keep[..., None]), reduction="none"
    ).mean(-1)
    return masked_mean(ce + beta_geo * geo, keep)


# 3. state dynamics
def dynamics_loss(pred, target, mask=None, beta_dyn: float = 1.0):
    """sum_{r,j} m [1 - cos(z_hat, sg(z_bar)) + beta_dyn SmoothL1(z_hat, sg(z_bar))]; pred/target (B, J, S, D), mask (B, J, S)."""
    keep = _mask_like(mask, pred[..., 0])
    p, t = _safe(pred, keep[..., None]), _safe(target.detach(), keep[..., None])
    cos = F.cosine_similarity(p, t, dim=-1, eps=1e-6)
    sl1 = F.smooth_l1_loss(p, t, reduction="none").mean(-1)
    return masked_mean(1 - cos + beta_dyn * sl1, keep)


# 4. contact and grasp
def contact_loss(contact_logit, grasp_logit, contact, grasp, contact_mask, grasp_mask=None):
    """BCE(contact) + BCE(grasp) over boundaries; (B, J) each; grasp_mask defaults to contact_mask."""
    return masked_bce(contact_logit, contact, contact_mask) + masked_bce(
        grasp_logit, grasp, contact_mask if grasp_mask is None else grasp_mask
    )


# 5. predicate establishment (+ conjunction)
def predicate_loss(establish_logit, establish, establish_mask, conjunction_logit, conjunction, conjunction_mask, beta_conj: float = 1.0):
    """sum_{p,j} m BCE(establish) + beta_and * L_conjunction; establish (B, J, L), conjunction (B, J)."""
    return masked_bce(establish_logit, establish, establish_mask) + beta_conj * masked_bce(
        conjunction_logit, conjunction, conjunction_mask
    )


# 6. relation preservation
def preserve_loss(preserve_logit, preserve, preserve_mask):
    """sum_{p,j} m BCE(preserve) for predicates true at the previous boundary; (B, J, L)."""
    return masked_bce(preserve_logit, preserve, preserve_mask)


# 7. phase and transition validity
def phase_loss(phase_logits, phase, phase_mask, valid_logit, valid, valid_mask, beta_tr: float = 1.0):
    """sum_j m [CE(phi_hat, phi) + beta_tr BCE(v_hat, v)]; phase_logits (B, J, P), phase (B, J) int."""
    keep = _mask_like(phase_mask, phase)
    logits = _safe(phase_logits, keep[..., None])
    ce = F.cross_entropy(rearrange(logits, "b j p -> b p j"), _safe(phase.long(), keep), reduction="none")
    return masked_mean(ce, keep) + beta_tr * masked_bce(valid_logit, valid, valid_mask)


# 8. fixture state
def fixture_loss(state_logit, state, joint_pred, joint, mask, beta_f: float = 1.0, joint_mask=None):
    """sum_{f,j} m [BCE(discrete) + beta_f SmoothL1(continuous)]; (B, J, F) each."""
    return masked_bce(state_logit, state, mask) + beta_f * masked_smooth_l1(
        joint_pred, joint, mask if joint_mask is None else joint_mask
    )


# 9. flow matching / 11. suffix inpainting
def flow_matching_loss(velocity, target, mask=None):
    """E ||v_psi(A^tau, tau) - (A+ - eps)||^2: squared error summed over action dims, masked mean over (B, H)."""
    keep = _mask_like(mask, velocity[..., 0])
    err = (_safe(velocity, keep[..., None]) - _safe(target, keep[..., None])).square().sum(-1)
    return masked_mean(err, keep)


def suffix_inpainting_loss(velocity, target, suffix_mask):
    """E ||M_{j*} * [v - (A+ - eps)]||^2, M zero on the retained prefix; (B, H, A), mask (B, H)."""
    return flow_matching_loss(velocity, target, suffix_mask)


# 10. hard-negative ranking
def ranking_loss(score_pos, score_neg, margin: float = 0.5, mask=None):
    """max(0, m - S(A+) + S(A-)); score_pos (B,), score_neg (B, Nn), mask (B, Nn)."""
    if score_neg.numel() == 0:
        return score_pos.sum() * 0.0
    keep = _mask_like(mask, score_neg)
    hinge = F.relu(margin - score_pos[:, None] + _safe(score_neg, keep))
    return masked_mean(hinge, keep)


@dataclass
class LossWeights:
    """lambda_* term weights, the three group weights rep / sem / policy (eq. total-loss) and the
    beta_* weights inside a term; 0 switches a term (or a whole group) off."""

    rep: float = 1.0
    sem: float = 1.0
    policy: float = 1.0
    lewm: float = 1.0
    sig: float = 0.09
    role: float = 1.0
    dyn: float = 1.0
    contact: float = 1.0
    predicate: float = 1.0
    preserve: float = 1.0
    phase: float = 1.0
    fixture: float = 1.0
    act: float = 1.0
    shuf: float = 1.0
    repair: float = 1.0
    beta_geo: float = 1.0
    beta_dyn: float = 1.0
    beta_conj: float = 1.0
    beta_tr: float = 1.0
    beta_f: float = 1.0
    margin: float = 0.5
    #: weight of the semantic terms on executed negatives' counterfactual outcome labels (0 = off)
    counterfactual: float = 1.0


#: The three groups of eq. (total-loss) and the named terms in each (appendix "Grouped Objective").
GROUPS = MappingProxyType(
    {
        "rep": ("lewm", "role", "dyn"),
        "sem": ("contact", "predicate", "preserve", "phase", "fixture"),
        "policy": ("act", "shuf", "suffix"),
    }
)
TERMS = tuple(k for names in GROUPS.values() for k in names)

#: Table 4 training variants as weight switches.
TABLE4_VARIANTS = MappingProxyType(
    {
        "full": {},
        "no_semantic_heads": {"contact": 0.0, "predicate": 0.0, "preserve": 0.0, "phase": 0.0, "fixture": 0.0},
        "no_shuffled_negatives": {"shuf": 0.0},
        "no_preservation": {"preserve": 0.0},
        "no_phase": {"phase": 0.0},
    }
)


def table4_weights(name: str, base: LossWeights | None = None) -> LossWeights:
    return dataclasses.replace(base or LossWeights(), **TABLE4_VARIANTS[name])


def _label(labels, key):
    return labels.get(key), labels.get(f"mask.{key}")


SEMANTIC_TERMS = GROUPS["sem"]


def semantic_terms(h: dict, labels: dict, w: LossWeights, zero: torch.Tensor, prefix: str = "") -> dict[str, torch.Tensor]:
    """The five semantic losses of head logits over boundaries 1..J (h: (N, J, ...), phase_valid
    (N, J)) against ``labels[prefix + key]`` with masks ``labels["mask." + prefix + key]``."""

    def lab(key):
        return labels.get(prefix + key)

    def msk(key):
        return labels.get(f"mask.{prefix}{key}")

    def have(*keys):
        return all(prefix + k in labels for k in keys)

    t = {}
    t["contact"] = (
        contact_loss(h["contact"], h["grasp"], lab("contact"), lab("grasp"), msk("contact"), msk("grasp"))
        if have("contact", "grasp") else zero
    )
    t["predicate"] = (
        predicate_loss(h["establish"], lab("establish"), msk("establish"), h["conjunction"], lab("conjunction"), msk("conjunction"), w.beta_conj)
        if have("establish", "conjunction") else zero
    )
    t["preserve"] = preserve_loss(h["preserve"], lab("preserve"), msk("preserve")) if have("preserve") else zero
    t["phase"] = (
        phase_loss(h["phase"], lab("phase"), msk("phase"), h["phase_valid"], lab("phase_valid"), msk("phase_valid"), w.beta_tr)
        if have("phase", "phase_valid") else zero
    )
    t["fixture"] = (
        fixture_loss(h["fixture_state"], lab("fixture_state"), h["fixture_joint"], lab("fixture_joint"), msk("fixture_state"), w.beta_f, msk("fixture_joint"))
        if have("fixture_state", "fixture_joint") else zero
    )
    return t


def counterfactual_terms(negative_heads: dict, labels: dict, w: LossWeights, zero: torch.Tensor) -> dict[str, torch.Tensor]:
    """Semantic losses of the negatives' rollouts against their EXECUTED outcomes.

    negative_heads: (B, Nn, J+1, ...) logits (phase_valid (B, Nn, J)); labels ``negative.<key>``
    (B, Nn, J, ...) with ``mask.negative.<key>`` (0 for unexecuted or padded negatives). A
    negative that was never executed has no outcome, so it contributes nothing here.
    """
    h = {}
    for k, v in negative_heads.items():
        v = v if k == "phase_valid" else v[:, :, 1:]
        h[k] = rearrange(v, "b n ... -> (b n) ...")
    flat = {}
    for k, v in labels.items():
        if (k.startswith("negative.") or k.startswith("mask.negative.")) and torch.is_tensor(v) and v.dim() >= 3:
            flat[k] = rearrange(v, "b n ... -> (b n) ...")
    return semantic_terms(h, flat, w, zero, prefix="negative.")


def srwm_objective(outputs: dict, labels: dict, weights: LossWeights | None = None, role_names=None, sigreg_fn=None) -> tuple[torch.Tensor, dict]:
    """Total loss and a dict of its eleven named terms (``TERMS``, unweighted) plus the three
    weighted group sums ``group.rep`` / ``group.sem`` / ``group.policy``, from ``WorldModel.forward``.

    labels (boundaries j = 1..J, each with an optional ``mask.<key>`` twin): contact, grasp,
    conjunction, phase (int), phase_valid: (B, J); establish, preserve: (B, J, L);
    fixture_state, fixture_joint: (B, J, F). Role binding (optional): ``target_patch`` /
    ``goal_patch`` (B, V*P) footprint distributions and ``target_center`` / ``goal_center``
    (B, V, 2) normalised centres, with masks (B,). Missing labels give a zero term.
    ``mask.negative`` (B, Nn) restricts the ranking loss to outcome-differing negatives.
    With ``outputs["negative_heads"]`` and ``negative.<key>`` labels, the semantic terms of the
    executed negatives' counterfactual outcomes are added as ``cf.<term>`` / ``group.cf``
    (weight ``weights.counterfactual`` inside the semantic group weight).
    sigreg_fn: see ``lewm_loss``.
    """
    w = weights or LossWeights()
    h = {k: (v[:, 1:] if k != "phase_valid" else v) for k, v in outputs["heads"].items()}
    zero = outputs["fm_velocity"].sum() * 0.0
    terms: dict[str, torch.Tensor] = {}
    terms["lewm"] = lewm_loss(outputs["lewm_pred"], outputs["lewm_target"], outputs["lewm_latents"], w.sig, sigreg_fn=sigreg_fn)
    terms["role"] = zero
    if role_names is not None and "role_patch_attention" in outputs:
        pa, geo, ms, tg, tgt_geo = [], [], [], [], []
        for r in ("target", "goal"):
            dist, m = _label(labels, f"{r}_patch")
            centre, _ = _label(labels, f"{r}_center")
            if r in role_names and dist is not None and centre is not None:
                i = role_names.index(r)
                pa.append(outputs["role_patch_attention"][:, i])
                g = rearrange(outputs["role_geometry"][:, i], "b (v c) -> b v c", c=5)[..., :2]
                geo.append(rearrange(g, "b v c -> b (v c)"))
                tg.append(dist)
                tgt_geo.append(rearrange(centre, "b v c -> b (v c)"))
                ms.append(torch.ones(dist.shape[0], device=dist.device) if m is None else m.float())
        if pa:
            terms["role"] = role_binding_loss(
                torch.stack(pa, 1), torch.stack(tg, 1), torch.stack(geo, 1), torch.stack(tgt_geo, 1), torch.stack(ms, 1), w.beta_geo
            )
    terms["dyn"] = dynamics_loss(outputs["dyn_pred"], outputs["dyn_target"], None, w.beta_dyn)

    terms.update(semantic_terms(h, labels, w, zero))
    terms["act"] = flow_matching_loss(outputs["fm_velocity"], outputs["fm_target"], outputs["fm_act_mask"])
    terms["shuf"] = ranking_loss(outputs["score_pos"], outputs["score_neg"], w.margin, labels.get("mask.negative"))
    terms["suffix"] = suffix_inpainting_loss(outputs["fm_velocity"], outputs["fm_target"], outputs["fm_suffix_mask"])
    lam = {
        "lewm": w.lewm, "role": w.role, "dyn": w.dyn, "contact": w.contact, "predicate": w.predicate,
        "preserve": w.preserve, "phase": w.phase, "fixture": w.fixture, "act": w.act, "shuf": w.shuf, "suffix": w.repair,
    }
    groups = {}
    for g, names in GROUPS.items():
        groups[g] = sum((lam[k] * terms[k] for k in names if lam[k] != 0.0), zero)
    total = sum((getattr(w, g) * v for g, v in groups.items() if getattr(w, g) != 0.0), zero)
    terms.update({f"group.{g}": v for g, v in groups.items()})
    neg_heads = outputs.get("negative_heads")
    if w.counterfactual != 0.0 and neg_heads and neg_heads["contact"].shape[1] > 0 and any(k.startswith("negative.") for k in labels):
        cf = counterfactual_terms(neg_heads, labels, w, zero)
        terms.update({f"cf.{k}": v for k, v in cf.items()})
        cf_sum = sum((lam[k] * cf[k] for k in SEMANTIC_TERMS if lam[k] != 0.0), zero)
        terms["group.cf"] = cf_sum
        if w.sem != 0.0:
            total = total + w.sem * w.counterfactual * cf_sum
    return total, terms

