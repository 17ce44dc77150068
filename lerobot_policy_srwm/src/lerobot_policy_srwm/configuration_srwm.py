"""``SrwmConfig``: LeRobot's view of an srwm checkpoint's ``config.json``.

srwm-train already writes LeRobot's layout (``checkpoints/<step>/pretrained_model/{config.json,
model.safetensors}``) and ``"type": "srwm"`` into ``config.json``. LeRobot parses that file into
the config class registered under its ``type`` and refuses any key the class does not declare,
so the fields below carry what srwm writes there unchanged (``format`` ... ``tag``); srwm's own
loader (``load_policy``, reached through ``srwm.eval.policy.load_generator``) reads the same file
for the model. A checkpoint this class saves again (``SrwmPolicy.save_pretrained``) keeps those
keys, so srwm's loader still reads it; LeRobot's own fields are extra keys that srwm ignores.

The decision-rule fields use ``srwm-eval``'s names (``data_manifests/runs/*.toml``: ``[decision]``,
``[protocol]``); ``run_config`` takes them from a registered run config (and its calibration
file, for eta and the call budget) instead, e.g. ``--policy.run_config=data_manifests/runs/X.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.optim.optimizers import AdamWConfig

#: srwm's camera keys (``srwm.inputs.CAMERA_KEYS``; LeRobot's LIBERO names) and state / action sizes
CAMERA_KEYS = ("observation.images.image", "observation.images.image2")
STATE_KEY = "observation.state"
ACTION_KEY = "action"
#: the decision rules the plugin runs (``srwm.eval.rules``); ``fixed`` takes ``candidate`` as its stream
RULES = ("candidate0", "fixed", "random", "selector", "full_resampling", "suffix_repair")


@PreTrainedConfig.register_subclass("srwm")
@dataclass
class SrwmConfig(PreTrainedConfig):
    # ---- written by srwm-train (srwm.records / train.checkpoint.save_pretrained); carried unchanged ----
    format: str = "srwm-checkpoint-1"
    variant: str = "srwm"
    model_config: dict = field(default_factory=dict)
    vocabulary: list = field(default_factory=list)
    norm_stats: dict = field(default_factory=dict)
    data_manifest_hashes: dict = field(default_factory=dict)
    train_config: dict = field(default_factory=dict)
    train_config_sha256: str | None = None
    table4: str | None = None
    step: int | None = None
    tag: str | None = None

    # ---- the decision rule (srwm-eval's [decision] / [protocol] names and defaults) ----
    rule: str = "candidate0"
    candidate: int = 0  # the stream of rule "fixed"
    K: int = 4  # candidates of the selector rules
    prefix_steps: int = 8  # control steps executed per replan (<= H)
    flow_steps: int = 0  # FM Euler steps; 0 = the model's default
    noise_scale: float = 1.0  # FM initial noise scale
    noise_seed: int = 0  # base of every candidate's recorded noise seed
    eta: float | None = None  # acceptance threshold of resampling / repair; None = -inf
    max_calls: int = 0  # generation calls per replan, every FM chunk counted; 0 = K
    fallback: str = "safe_stop"
    gripper: str = "continuous"  # or "sign" / "hysteresis" (srwm.eval.safety)
    gripper_threshold: float = 0.5
    run_config: str = ""  # a registered run config whose [decision] / [protocol] / calibration replace the above
    run_checkpoint: str = ""  # its [[checkpoints]] entry (name) whose calibration applies; default: the first
    n_leaves: int = 0  # goal leaves of the task; 0 = from the BDDL of the LIBERO task whose language matches

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    def __post_init__(self):
        super().__post_init__()
        if self.rule not in RULES:
            raise ValueError(f"policy.rule {self.rule!r} is not one of {list(RULES)}")
        if self.format != "srwm-checkpoint-1":
            raise ValueError(f"config.json format {self.format!r}: this plugin reads 'srwm-checkpoint-1'")
        if not self.input_features and self.model_config:  # a checkpoint's; a fresh policy takes the dataset's / env's
            size = int((self.model_config.get("backbone") or {}).get("image_size", 128))
            self.input_features = {k: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for k in CAMERA_KEYS}
            self.input_features[STATE_KEY] = PolicyFeature(FeatureType.STATE, (int(self.model_config.get("state_dim", 8)),))
        if not self.output_features and self.model_config:
            self.output_features = {ACTION_KEY: PolicyFeature(FeatureType.ACTION, (int(self.model_config.get("action_dim", 7)),))}

    # ---- time layout (the model config's; srwm.model.config) ----
    @property
    def chunk_len(self) -> int:
        from srwm.model.config import ModelConfig  # the one reader of a checkpoint's time base

        return ModelConfig.from_dict(self.model_config).chunk_len if self.model_config else 16

    @property
    def observation_delta_indices(self) -> None:
        # one frame per sample: forward() builds the history the evaluator's first replan sees
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        # an H-step chunk of control actions (a dataset recorded at the 20 Hz control rate)
        return list(range(self.chunk_len))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        tc = self.train_config or {}
        return AdamWConfig(lr=float(tc.get("lr", 1e-4)), weight_decay=float(tc.get("weight_decay", 1e-4)))

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        missing = [k for k in (*CAMERA_KEYS, STATE_KEY) if k not in self.input_features]
        if missing:
            raise ValueError(f"srwm policy needs input features {missing} (srwm's LIBERO keys)")


__all__ = ["SrwmConfig", "CAMERA_KEYS", "STATE_KEY", "ACTION_KEY", "RULES"]
