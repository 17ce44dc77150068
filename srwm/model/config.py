"""Model configuration: plain dataclasses, two named presets (``paper``, ``cpu``).

Every width and count of every SR-WM module lives here, so a checkpoint can be
rebuilt from ``dataclasses.asdict(config)`` alone. Nothing here is asserted
against the paper's parameter totals; ``python -m srwm.model.summary`` counts
them from the built modules.

Time convention shared with the data windows: ``time_base`` (``srwm.timebase``, the
one definition) cuts a chunk of H = ``chunk_len`` control actions into J =
``num_segments`` segments of ``segment_len = H / J`` steps. History frames and
future (boundary) frames are spaced one segment apart, so the LeWM predictor's
unit step is one segment. A checkpoint stores it under ``model_config.time_base``.
"""

from __future__ import annotations

import dataclasses
from types import MappingProxyType
from dataclasses import dataclass, field

from srwm.confio import check_keys
from srwm.timebase import TimeBase, TimedConfig
from srwm.vocab import MAX_LEAVES, PHASES, ROLES  # noqa: F401  (PHASES, ROLES re-exported: the head sizes read them)


@dataclass
class BackboneConfig:
    """LeWM backbone: ViT encoder, CLS projector, AdaLN-zero causal predictor.

    Defaults follow LeWM's released config (``config/train/model/lewm.yaml``): ViT-Tiny
    (192-d, 12 layers, 3 heads) at patch 14 / 224 px; predictor depth 6, 16 heads of 64,
    MLP 2048, dropout 0.1; projector and predictor projection MLPs with hidden 2048 and
    BatchNorm. The CLS projector here reads the concatenated CLS tokens of all views.
    """

    image_size: int = 224
    patch_size: int = 14
    num_views: int = 2
    embed_dim: int = 192
    encoder_depth: int = 12
    encoder_heads: int = 3
    encoder_mlp_ratio: float = 4.0
    projector_hidden: int = 2048
    predictor_depth: int = 6
    predictor_heads: int = 16
    predictor_dim_head: int = 64
    predictor_mlp_dim: int = 2048
    max_frames: int = 16
    dropout: float = 0.1  # predictor dropout, as LeWM's ARPredictor


@dataclass
class EntityConfig:
    """Soft entity encoder (N learned queries over multi-view patch tokens)."""

    num_entities: int = 8
    iterations: int = 3
    heads: int = 4
    mlp_ratio: float = 4.0
    motion_dim: int = 32
    # optional mask prior (eq. mask-prior)
    lambda_seg: float = 1.0
    drop_proposal_set: float = 0.2
    drop_proposal: float = 0.2
    drop_bias: float = 0.2


@dataclass
class InstructionConfig:
    """Offline instruction encoder: learned word embedding + small transformer."""

    vocab_size: int = 512
    max_tokens: int = 24
    depth: int = 2
    heads: int = 4


@dataclass
class DynamicsConfig:
    """Action encoder and gated role dynamics."""

    action_encoder_depth: int = 2
    depth: int = 3
    heads: int = 4
    mlp_ratio: float = 4.0
    gate_bias_init: float = -1.0


@dataclass
class FlowConfig:
    """Flow-matching action head."""

    width: int = 384
    depth: int = 6
    heads: int = 6
    mlp_ratio: float = 4.0
    sample_steps: int = 10


@dataclass
class HeadsConfig:
    """Semantic heads and stage-aware selector."""

    readout_heads: int = 4
    hidden: int = 256
    selector_hidden: int = 256
    stage_dim: int = 32
    violation_threshold: float = 0.5


LEGACY_TIME_KEYS = ("chunk_len", "num_segments")  # model_config keys of checkpoints before time_base


@dataclass
class ModelConfig(TimedConfig):
    name: str = "paper"
    d_model: int = 192
    action_dim: int = 7
    state_dim: int = 8
    # H and J in 20 Hz control steps; a model reads frames at segment boundaries whatever a dataset's
    # frame stride, so its own stride is 1 (the windows check H and J against the dataset's)
    time_base: TimeBase = field(default_factory=TimeBase)
    history: int = 3
    max_leaves: int = MAX_LEAVES
    max_fixtures: int = 4  # fixture slots are the goal leaves' (labels are per leaf), so = max_leaves
    num_phases: int = len(PHASES)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    entity: EntityConfig = field(default_factory=EntityConfig)
    instruction: InstructionConfig = field(default_factory=InstructionConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    heads: HeadsConfig = field(default_factory=HeadsConfig)
    #: LayerNorm on every role state and on the relation query's interaction features. Without
    #: it nothing bounds the role states' scale and the relation features (products of role
    #: states) square it: the cpu SR-WM's role states grew 1e4x and its FM error 1e8x after
    #: ~2,400 steps at lr 1e-3. True in both presets; the False default rebuilds checkpoints
    #: written before the field existed exactly as they were trained.
    role_norm: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.time_base, dict):  # from a saved config
            self.time_base = TimeBase.from_dict(self.time_base, "model_config.time_base")
        if self.max_fixtures != self.max_leaves:
            # the label schema stores fixture_state / fixture_joint per goal leaf (DESIGN §5)
            raise ValueError(f"max_fixtures={self.max_fixtures} must equal max_leaves={self.max_leaves}")
        if self.history + self.num_segments - 1 > self.backbone.max_frames:
            raise ValueError("the LeWM predictor's window history + num_segments - 1 exceeds backbone.max_frames")
        if self.backbone.image_size % self.backbone.patch_size:
            raise ValueError("image_size must be a multiple of patch_size")

    @property
    def patches_per_view(self) -> int:
        g = self.backbone.image_size // self.backbone.patch_size
        return g * g

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, file: str = "<model config>") -> "ModelConfig":
        """A saved ``to_dict()`` (a checkpoint's ``model_config``) -> ModelConfig; an unknown key raises
        ValueError naming ``file`` and the table (keys a config lacks take today's defaults)."""
        check_keys(d, {f.name for f in dataclasses.fields(cls)} | set(LEGACY_TIME_KEYS), "model_config", file)
        d = dict(d)
        if LEGACY_TIME_KEYS[0] in d or LEGACY_TIME_KEYS[1] in d:  # checkpoints from before the time_base key
            if "time_base" in d:
                raise ValueError(f"{file}: model_config has both time_base and {list(LEGACY_TIME_KEYS)}")
            d["time_base"] = TimeBase(int(d.pop("chunk_len", TimeBase.chunk)), int(d.pop("num_segments", TimeBase.segments)))
        subs = {
            "backbone": BackboneConfig,
            "entity": EntityConfig,
            "instruction": InstructionConfig,
            "dynamics": DynamicsConfig,
            "flow": FlowConfig,
            "heads": HeadsConfig,
        }
        for k, c in subs.items():
            if k in d and isinstance(d[k], dict):
                check_keys(d[k], {f.name for f in dataclasses.fields(c)}, f"model_config.{k}", file)
                d[k] = c(**d[k])
        return cls(**d)


def paper_config() -> ModelConfig:
    """Paper scale: ViT-Tiny (192-d, 12 layers, patch 14 at 224 px) + LeWM predictor."""
    return ModelConfig(name="paper", role_norm=True)


def cpu_config() -> ModelConfig:
    """Tiny model that trains on 2 CPU cores in minutes (2 cameras, 64x64 images)."""
    return ModelConfig(
        name="cpu",
        d_model=64,
        role_norm=True,
        time_base=TimeBase(chunk=16, segments=4),  # 20 Hz control steps, as paper (0.8 s); 4 segments of 4 steps
        history=2,
        backbone=BackboneConfig(
            image_size=64,
            patch_size=8,
            embed_dim=64,
            encoder_depth=2,
            encoder_heads=2,
            encoder_mlp_ratio=2.0,
            projector_hidden=128,
            predictor_depth=2,
            predictor_heads=2,
            predictor_dim_head=32,
            predictor_mlp_dim=128,
            dropout=0.0,
        ),
        entity=EntityConfig(num_entities=6, iterations=2, heads=2, mlp_ratio=2.0, motion_dim=16),
        instruction=InstructionConfig(vocab_size=256, max_tokens=24, depth=1, heads=2),
        dynamics=DynamicsConfig(action_encoder_depth=1, depth=1, heads=2, mlp_ratio=2.0),
        flow=FlowConfig(width=64, depth=2, heads=2, mlp_ratio=2.0, sample_steps=5),
        heads=HeadsConfig(readout_heads=2, hidden=64, selector_hidden=64, stage_dim=16),
    )


CONFIGS = MappingProxyType({"paper": paper_config, "cpu": cpu_config})


def get_config(name: str) -> ModelConfig:
    try:
        return CONFIGS[name]()
    except KeyError:
        raise KeyError(f"unknown model config {name!r}; known: {sorted(CONFIGS)}") from None
