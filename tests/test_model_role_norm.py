"""ModelConfig.role_norm: role states stay bounded when the weights feeding them grow (the cpu run's divergence)."""

import torch

from srwm.model.config import ModelConfig, cpu_config, paper_config
from srwm.model.entities import GEOM_PER_VIEW, SoftEntities
from srwm.model.roles import RoleBinder

torch.set_num_threads(1)
CFG = cpu_config()
D, V = CFG.d_model, CFG.backbone.num_views
P = (CFG.backbone.image_size // CFG.backbone.patch_size) ** 2


def _inputs(b=2, t=3, n=6):
    g = torch.Generator().manual_seed(0)
    ents = SoftEntities(
        appearance=torch.randn(b, t, n, D, generator=g),
        geometry=torch.rand(b, t, n, GEOM_PER_VIEW * V, generator=g),
        motion=torch.randn(b, t, n, CFG.entity.motion_dim, generator=g),
        confidence=torch.rand(b, t, n, 1, generator=g),
        attention=torch.rand(b, t, n, V * P, generator=g).softmax(-1),
    )
    return ents, torch.randn(b, t, CFG.state_dim, generator=g), torch.randn(b, 5, D, generator=g)


def _binder(norm: bool) -> RoleBinder:
    torch.manual_seed(0)
    de = D + GEOM_PER_VIEW * V + CFG.entity.motion_dim + 1
    return RoleBinder(D, de, GEOM_PER_VIEW * V, CFG.state_dim, 2, CFG.history, norm_states=norm).eval()


def _scaled_states(norm: bool, scale: float) -> torch.Tensor:
    """Role tokens (B, T, R, D) after multiplying every query/output projection weight by ``scale``."""
    binder = _binder(norm)
    with torch.no_grad():
        for name, p in binder.named_parameters():
            if name.endswith("weight") and p.dim() == 2 and ("query" in name or name.startswith("out.") or "proprio" in name):
                p.mul_(scale)
    ents, proprio, instr = _inputs()
    return binder(ents, proprio, instr).tokens


def test_role_states_stay_bounded_when_the_query_weights_grow():
    base_off, big_off = _scaled_states(False, 1.0), _scaled_states(False, 10.0)
    base_on, big_on = _scaled_states(True, 1.0), _scaled_states(True, 10.0)
    rel = 3  # ROLES order: gripper, target, goal, relation, phase
    # without the norm the relation state grows far faster than the 10x (its features multiply role states)
    grow_off = big_off[..., rel, :].abs().max() / base_off[..., rel, :].abs().max()
    assert grow_off > 100
    # with it every role token is LayerNormed: unit RMS at init whatever the scale upstream
    rms = big_on.pow(2).mean(-1).sqrt()
    torch.testing.assert_close(rms, torch.ones_like(rms), atol=1e-3, rtol=1e-3)
    assert big_on.abs().max() < 3 * base_on.abs().max() + 1


def test_presets_turn_it_on_and_old_checkpoint_configs_keep_it_off():
    assert cpu_config().role_norm and paper_config().role_norm
    old = cpu_config().to_dict()
    del old["role_norm"]  # a config.json written before the field existed
    assert ModelConfig.from_dict(old).role_norm is False
    assert ModelConfig.from_dict(cpu_config().to_dict()).role_norm is True
