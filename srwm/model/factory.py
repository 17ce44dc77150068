"""``build_model(config, variant)``: SR-WM, its baselines and the Table 5 ladder.

Every variant shares the backbone, FM head (conditioned on the state and the
instruction), semantic heads and selector; the ladder changes only the state:
5 slots -> 5 slots + a global instruction token -> target + goal roles ->
+ relation -> + gripper, phase (= SR-WM).

The Table 4 training variants (no semantic heads, no shuffled negatives, no
preservation loss, no phase loss) are loss switches, see ``losses.TABLE4_VARIANTS``.
"""

from __future__ import annotations

from types import MappingProxyType

from .config import ModelConfig, get_config
from .variants import LatentStateModel, RoleStateModel, SlotStateModel
from .world_model import WorldModel

#: variant name -> (description, paper table row)
VARIANTS = MappingProxyType(
    {
        "srwm": "SR-WM role-conditioned FM (Tables 2, 7; Table 5 full row)",
        "lewm_fm": "LeWM latent + FM (monolithic latent, LeWM predictor rollout)",
        "instance_slots_fm": "Instance slots + FM (N soft entities as exchangeable slots; instruction only downstream)",
        "ladder_slots": "Table 5: five instance slots (instruction only downstream: FM head, semantic heads)",
        "ladder_slots_instruction": "Table 5: object slots + instruction (a global instruction token in the state)",
        "ladder_target_goal": "Table 5: target + goal roles",
        "ladder_target_goal_relation": "Table 5: target + goal + relation",
        "ladder_full": "Table 5: SR-WM (+ gripper, phase) = srwm",
    }
)


def build_model(config: ModelConfig | str, variant: str = "srwm") -> WorldModel:
    cfg = get_config(config) if isinstance(config, str) else config
    if variant in ("srwm", "ladder_full"):
        return RoleStateModel(cfg, variant=variant)
    if variant == "lewm_fm":
        return LatentStateModel(cfg)
    if variant == "instance_slots_fm":
        return SlotStateModel(cfg, None, False, variant)
    if variant == "ladder_slots":
        return SlotStateModel(cfg, 5, False, variant)
    if variant == "ladder_slots_instruction":
        return SlotStateModel(cfg, 5, True, variant)
    if variant == "ladder_target_goal":
        return RoleStateModel(cfg, ("target", "goal"), variant)
    if variant == "ladder_target_goal_relation":
        return RoleStateModel(cfg, ("target", "goal", "relation"), variant)
    raise KeyError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}")
