"""SR-WM model: LeWM backbone, soft entities, role binding, gated role dynamics, semantic heads,
flow-matching action head, stage-aware selector, and the baselines (paper §4, appendix "Model Specification").

    from srwm.model import build_model, get_config, random_inputs
    model = build_model(get_config("cpu"), "srwm")
"""

from .config import PHASES, ROLES, ModelConfig, cpu_config, get_config, paper_config
from .factory import VARIANTS, build_model
from srwm.inputs import ModelInputs, random_inputs
from .world_model import Encoding, WorldModel

__all__ = [
    "PHASES", "ROLES", "ModelConfig", "cpu_config", "get_config", "paper_config",
    "VARIANTS", "build_model", "ModelInputs", "random_inputs", "Encoding", "WorldModel",
]
