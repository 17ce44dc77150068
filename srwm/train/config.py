"""Training run configuration: dataclasses, loadable from a TOML file under ``data_manifests/train/``.

Everything that decides a run is here (and is written into every checkpoint and
the run's ``train_config.json``), so a run is reproducible from one file. The
acceptance thresholds are part of it: they are registered before training and a
resumed run refuses a config whose acceptance block differs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from srwm.confio import build_dataclass, check_keys, config_hash, read_toml
from srwm.model.factory import VARIANTS
from srwm.model.losses import TABLE4_VARIANTS, LossWeights


@dataclass
class AcceptanceConfig:
    """Checkpoint eligibility (appendix "Acceptance Criteria"), registered before training.

    A checkpoint is eligible only if its validation ShuffleGap >= ``min_shuffle_gap`` and
    its RankAcc >= ``min_rank_acc``, and none of binding accuracy, relation AUROC and phase
    macro-F1 has collapsed: below ``floor`` or below ``(1 - max_relative_drop)`` x the best
    value seen so far in the run, and (``max_fm_growth``) its FM action error is finite and at
    most that multiple of the lowest seen so far. Eligible checkpoints are ranked by the
    closed-loop hook when one is configured, else by ``select_metric`` (validation data only);
    a tie breaks on the lower FM action error, then on the earlier step.
    """

    min_shuffle_gap: float = 0.0
    min_rank_acc: float = 0.5
    floor: dict = field(default_factory=lambda: {"binding_acc": 0.0, "relation_auroc": 0.5, "phase_macro_f1": 0.0})
    max_relative_drop: float = 0.5
    #: ineligible when the val FM action error exceeds this multiple of the lowest one seen so far in
    #: the run (a diverging action head); None = not checked
    max_fm_growth: float | None = None
    select_metric: str = "rank_acc"  # ties break on the lower FM action error, then the earlier step
    #: "module:function" called as fn(pretrained_model_dir: Path, step: int) -> validation success in [0, 1]
    closed_loop_hook: str | None = None
    #: issue 23: margin and RankAcc are read only on the negative types whose model-free kinematic
    #: scorer (``labeling.kinematic``) ranks at most this well on the same validation pairs, i.e. near
    #: chance: types kinematics alone separates say nothing about the world model. None = every type
    #: pooled (the rule of the runs registered before the option)
    kinematic_near_chance: float | None = None
    #: with ``kinematic_near_chance``: ineligible unless the model's RankAcc on those types beats the
    #: kinematic scorer's on the same pairs by at least this (a ranking the shortcut explains)
    min_margin_over_kinematic: float = 0.05

    def __post_init__(self):
        if self.kinematic_near_chance is not None and not 0.5 <= self.kinematic_near_chance < 1.0:
            raise ValueError(f"acceptance.kinematic_near_chance is a kinematic RankAcc in [0.5, 1), got "
                             f"{self.kinematic_near_chance}")
        if self.max_fm_growth is not None and not self.max_fm_growth > 1.0:
            raise ValueError(f"acceptance.max_fm_growth must be > 1 (a multiple of the lowest FM error), got {self.max_fm_growth}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if self.kinematic_near_chance is None:  # runs registered before the option hash (and resume) as they did
            d.pop("kinematic_near_chance")
            d.pop("min_margin_over_kinematic")
        return d

    def sha256(self) -> str:
        return config_hash(self.to_dict())


@dataclass
class TrainConfig:
    model: str = "cpu"  # srwm.model.config preset
    variant: str = "srwm"  # srwm.model.factory.VARIANTS
    table4: str = "full"  # srwm.model.losses.TABLE4_VARIANTS switch
    data: list = field(default_factory=list)  # dataset roots (built by srwm-label build)
    seed: int = 0
    batch_size: int = 8
    lr: float = 3e-4
    weight_decay: float = 0.05
    betas: tuple = (0.9, 0.95)
    warmup_steps: int = 50
    #: after warmup the lr follows a cosine from ``lr`` down to ``lr_floor x lr`` at step
    #: ``lr_decay_steps`` (None = max_steps) and stays there
    lr_floor: float = 0.1
    lr_decay_steps: int | None = None
    grad_clip: float = 1.0
    max_steps: int = 2000
    max_minutes: float | None = None
    epochs: int | None = None  # None = until max_steps / max_minutes
    epoch_len: int | None = None  # draws per epoch (None = number of windows)
    repair_prob: float = 0.5  # rows trained with suffix inpainting
    counterfactual: bool = True  # executed negatives' outcomes supervise the semantic heads
    sigreg_projections: int = 1024
    #: per-draw window sampler: duplicate cap per epoch, fraction drawn for a ranking negative
    segment_cap: int | None = 8
    negative_fraction: float = 0.25
    pool_schedule: dict = field(default_factory=dict)  # PoolSchedule fields (start, end, ramp_steps)
    num_workers: int = 0
    #: split the validation metrics and acceptance read: "val" (held-out episodes). "train" only for
    #: datasets without a val split (the smoke build); the records and the selection then say so.
    val_split: str = "val"
    val_max_windows: int | None = 256
    val_every_steps: int | None = None  # validate also every N steps (default: at each epoch end)
    log_every: int = 10
    precision: str = "auto"  # auto (bf16 where the device has it) | bf16 | fp32
    device: str = "auto"  # auto | cpu | cuda
    keep_last: int = 5  # checkpoints kept besides the selected one (0 = keep all)
    # also keep every checkpoint whose step is a multiple of this (0 = none): the registered subset that
    # `srwm-eval select` ranks by closed-loop validation success after training
    keep_every: int = 0
    demos_per_task: int | None = None  # train on the first N expert demonstrations per task (None = all)
    # redraw curves.png at a validation only when this many seconds have passed since the last drawing
    # (and always at the end): matplotlib took ~1.5 s a drawing, more than the validation itself
    plot_every_s: float = 300.0
    # intra-op threads on CPU (0 = torch's default, one per core). Two jobs on 2 cores: 1 each. With the
    # default, a step shared with a build took 1.0 s, with 1 thread 0.4 s (the memorisation runs' logs)
    num_threads: int = 0
    loss_weights: dict = field(default_factory=dict)  # LossWeights overrides
    #: train and validate with every image zeroed: the blind shortcut baseline beside a ranking figure
    #: (issue 23; it ranks from actions, state and instruction alone). Not for closed-loop evaluation
    blind_images: bool = False
    #: a trained checkpoint (a run dir: its selection.json's step; or a pretrained_model dir) whose weights
    #: and normalisation start this run instead of a random init: a data-aggregation round fine-tunes the
    #: previous round's policy on the aggregate (issue 22). Same model preset and variant. "" = from scratch
    #: (the paper's); a resumed run continues from its own last checkpoint either way
    init_from: str = ""
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)

    def __post_init__(self):
        if isinstance(self.acceptance, dict):
            self.acceptance = AcceptanceConfig(**self.acceptance)
        self.betas = tuple(self.betas)
        self.data = [str(d) for d in self.data]
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; known: {sorted(VARIANTS)}")
        if self.table4 not in TABLE4_VARIANTS:
            raise ValueError(f"unknown Table 4 switch {self.table4!r}; known: {sorted(TABLE4_VARIANTS)}")
        if self.val_split not in ("val", "train"):
            raise ValueError(f"val_split must be 'val' or 'train', got {self.val_split!r}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision must be auto, bf16 or fp32, got {self.precision!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if not 0.0 <= self.lr_floor <= 1.0:
            raise ValueError(f"lr_floor is a fraction of lr in [0, 1], got {self.lr_floor}")
        if self.lr_decay_steps is not None and self.lr_decay_steps <= self.warmup_steps:
            raise ValueError(f"lr_decay_steps {self.lr_decay_steps} must exceed warmup_steps {self.warmup_steps}")
        if self.batch_size < 2:
            raise ValueError("batch_size must be >= 2 (BatchNorm in the LeWM projector, SIGReg over the batch)")
        unknown = set(self.loss_weights) - {f.name for f in dataclasses.fields(LossWeights)}
        if unknown:
            raise ValueError(f"unknown loss weight(s) {sorted(unknown)}")

    def weights(self) -> LossWeights:
        w = dataclasses.replace(LossWeights(), **self.loss_weights)
        w = dataclasses.replace(w, **TABLE4_VARIANTS[self.table4])
        if not self.counterfactual:
            w = dataclasses.replace(w, counterfactual=0.0)
        return w

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        if not self.blind_images:  # configs from before the option hash (and resume) as they did
            d.pop("blind_images")
        if not self.init_from:  # likewise
            d.pop("init_from")
        return d

    def lr_factor(self, step: int) -> float:
        """Multiplier of ``lr`` for optimiser step ``step`` (0-based): linear warmup, then cosine to ``lr_floor``."""
        if step < self.warmup_steps:
            return (step + 1) / max(self.warmup_steps, 1)
        end = self.lr_decay_steps if self.lr_decay_steps is not None else self.max_steps
        p = min((step - self.warmup_steps) / max(end - self.warmup_steps, 1), 1.0)
        return self.lr_floor + (1.0 - self.lr_floor) * 0.5 * (1.0 + math.cos(math.pi * p))

    @classmethod
    def from_dict(cls, d: dict, file: str = "<train config>") -> "TrainConfig":
        if isinstance(d.get("loss_weights"), dict):
            check_keys(d["loss_weights"], {f.name for f in dataclasses.fields(LossWeights)}, "loss_weights", file)
        # keys and types checked as every other config's (confio); the nested [acceptance] too
        return build_dataclass(cls, d, "train", file, ValueError, top="train")

    def sha256(self) -> str:
        return config_hash(self.to_dict())


def with_defaults(saved: dict, defaults: dict) -> dict:
    """``saved`` with the keys it lacks (fields added after it was written) taken from ``defaults``, nested."""
    out = dict(saved)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict) and k != "floor":
            out[k] = with_defaults(out[k], v)
    return out


def load_train_config(path: str | Path, **overrides) -> TrainConfig:
    """A TOML run file: top-level TrainConfig fields, ``[acceptance]``, ``[loss_weights]``,
    ``[pool_schedule]``. Relative ``data`` paths are taken from the current directory."""
    path = Path(path)
    d = read_toml(path, "train config")
    d.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return TrainConfig.from_dict(d, str(path))
    except (TypeError, ValueError) as e:
        raise ValueError(e if str(e).startswith(str(path)) else f"{path}: {e}") from None
