"""The frozen closed-loop protocol and the run configs that register it (`data_manifests/runs/*.toml`).

A run config is parsed into frozen dataclasses; a key the dataclasses do not declare
is an error naming the file and the key. What the config registers before any
rollout: checkpoints, suite, tasks, the official LIBERO test init indices, the
environment seeds, K, H, the executed prefix, the decision rules, the generation-call
budget and the calibration file. Calibration values (best fixed ID, repair threshold
eta, call budget) come only from a calibration file made on validation episodes from
*sampled* placements (`srwm-eval calibrate`); a calibration made on official init
states is refused.

Step limits are those of published LIBERO evaluations (OpenVLA, openpi): spatial 220,
object 280, goal 300, libero_10 520 control steps after 10 no-op wait steps; LeRobot's
LIBERO env uses 280 for libero_spatial. Which one a run used is in every record.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from srwm.confio import build_dataclass, config_hash, read_toml
from srwm.records.calibration import (Calibration, CalibrationError, GeneratorCalibration, read_calibration,
                                      write_calibration)
from srwm.records.outcomes import MASK_CONDITIONS, RULES  # the record schema names the rules

#: control steps after the wait steps (OpenVLA / openpi LIBERO evaluation)
STEP_LIMITS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
STEP_LIMIT_SOURCE = ("OpenVLA/openpi LIBERO evaluation (spatial 220, object 280, goal 300, libero_10 520); "
                     "LeRobot's LIBERO env uses 280 for libero_spatial")
WAIT_STEPS = 10

#: the decision rules of Table 1, in the order a run executes them per init

FALLBACKS = ("safe_stop", "prior")
GRIPPER_MODES = ("continuous", "sign", "hysteresis")


class RunConfigError(ValueError):
    pass


@dataclass(frozen=True)
class CheckpointEntry:
    """One generator: `path` is a training run dir or a `pretrained_model` dir (contract 3), a checkpoint
    `lerobot-train` wrote (Candidate 0 of that LeRobot policy, ``eval.lerobot_policy``), or
    `random:<variant>` for a freshly initialised `cpu` model (pipeline checks only)."""

    name: str
    path: str
    calibration: str = ""  # key in the calibration file; default: `name`
    min_step: int = 0  # `srwm-eval select` only: the earliest kept checkpoint it considers (0 = every one)
    #: a LeRobot policy checkpoint only (eval.lerobot_policy): its training dataset's fps (0 = read the dataset
    #: its train_config.json names)
    fps: int = 0


@dataclass(frozen=True)
class DecisionConfig:
    K: int = 4
    rules: tuple[str, ...] = RULES
    prefix_steps: int = 8  # control steps executed per replan (<= H)
    flow_steps: int = 0  # FM Euler steps; 0 = the model's own default
    noise_scale: float = 1.0  # FM initial noise scale (1 = the paper's sampler; 0 = from zero noise)
    noise_seed: int = 0  # base of every candidate's recorded noise seed
    fallback: str = "safe_stop"  # when no chunk passes acceptance within the budget
    delta_dup: float = 0.05  # near-duplicate threshold (RMS over the normalised chunk) for effective coverage
    temporal_ensemble: bool = False  # execute the weighted mean of overlapping chunks (ACT); off = the paper's
    ensemble_m: float = 0.0  # ensemble weights exp(-m i), i = 0 the oldest prediction (0 = plain mean)


@dataclass(frozen=True)
class ProtocolConfig:
    step_limit: int = 0  # 0 = STEP_LIMITS[suite]
    wait_steps: int = WAIT_STEPS
    render_size: int = 0  # camera render size: the training dataset's image_size (0 = from the checkpoint)
    fast_render: bool = True  # as the dataset builder renders (no shadows / reflections)
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    mask_condition: str = "none"  # oracle / corrupt: simulator segmentation reaches the model (registered)
    mask_corruption: float = 0.3  # corrupt: fraction of mask pixels flipped (seeded)
    gripper: str = "continuous"  # "sign": the executed gripper command is binarised to -1 / +1; "hysteresis":
    gripper_threshold: float = 0.5  # binarised too, closing above +threshold, opening below -threshold (eval.safety)


@dataclass(frozen=True)
class ValidationConfig:
    """Sampled placements (LIBERO's own sampler under these seeds) used by `calibrate`."""

    tasks: tuple[int, ...] = ()  # default: the run's tasks
    placement_seeds: tuple[int, ...] = (100, 101)
    step_limit: int = 0  # 0 = the protocol's
    eta_quantile: float = 0.25  # eta = this quantile of the selector's best score on validation replans
    repair_calls: int = 2  # extra one-chunk generation calls per replan (both resample and repair)


@dataclass(frozen=True)
class RunConfig:
    name: str
    suite: str
    tasks: tuple[int, ...]
    checkpoints: tuple[CheckpointEntry, ...]
    test_inits: tuple[int, ...] = ()  # official init indices (placement = "official")
    # placement = "sampled": start from LIBERO's sampler under these seeds instead (the seeds of a training
    # build's episodes: does the generator reproduce its own demonstrations?); rows say split = placement_split,
    # never "test", so no test table takes them
    placement: str = "official"
    placement_seeds: tuple[int, ...] = ()
    placement_split: str = "train"
    seeds: tuple[int, ...] = (0,)
    description: str = ""
    calibration: str = ""  # path of the calibration file (required by best_fixed / selector rules)
    video: bool = False
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    path: str = ""
    root: str = ""

    @property
    def step_limit(self) -> int:
        return self.protocol.step_limit or STEP_LIMITS[self.suite]

    def resolve(self, p: str) -> str:
        if p.startswith("replay:"):  # replay:<dataset dir>, relative to the config like any path
            return "replay:" + self.resolve(p.split(":", 1)[1])
        if not p or p.startswith("random:") or Path(p).is_absolute():
            return p
        return str(Path(self.root) / p)

    @property
    def sampled(self) -> bool:
        return self.placement == "sampled"

    def units(self) -> tuple[tuple[int, str, str], ...]:
        """(init, init_kind, split) of every start: official test inits, or sampled placement seeds."""
        if self.sampled:
            return tuple((s, "sampled", self.placement_split) for s in self.placement_seeds)
        return tuple((i, "official", "test") for i in self.test_inits)

    def stage(self, rules=None, checkpoints=None) -> tuple[set[str], set[str]]:
        """A stage of the run: these registered rule and [[checkpoints]] names (None = every one)
        -> (rules, checkpoint names); a name that is not registered is refused."""
        reg_rules, reg_cks = set(self.decision.rules), {c.name for c in self.checkpoints}
        rules, cks = set(rules or reg_rules), set(checkpoints or reg_cks)
        for what, got, reg in (("rules", rules, reg_rules), ("checkpoints", cks, reg_cks)):
            if got - reg:
                raise RunConfigError(f"{self.path}: stage {what} {sorted(got - reg)} are not registered "
                                     f"(registered: {sorted(reg)})")
        return rules, cks

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("path"), d.pop("root")
        for ck in d["checkpoints"]:  # configs from before selection's min_step hash as they did
            if not ck["min_step"]:
                ck.pop("min_step")
        if not self.sampled:  # official runs hash as before the sampled option existed (resume stays valid)
            for k in ("placement", "placement_seeds", "placement_split"):
                d.pop(k)
        if self.protocol.gripper != "hysteresis":  # likewise runs from before the hysteresis option
            d["protocol"].pop("gripper_threshold")
        if self.decision.noise_scale == 1.0:  # and before the noise-scale option
            d["decision"].pop("noise_scale")
        if not self.decision.temporal_ensemble:  # and before the ensembling option
            d["decision"].pop("temporal_ensemble"), d["decision"].pop("ensemble_m")
        return d

    def hash(self) -> str:
        return config_hash(self.to_dict())

    def protocol_note(self) -> str:
        return (f"{self.suite}: step limit {self.step_limit} control steps at 20 Hz after "
                f"{self.protocol.wait_steps} no-op wait steps; limits from {STEP_LIMIT_SOURCE}")


# ------------------------------------------------------------------------------------ parsing

CALIBRATED_RULES = frozenset({"best_fixed", "full_resampling", "suffix_repair"})  # read the calibration file


def _validate(c: RunConfig, file: str) -> None:
    def bad(msg):
        raise RunConfigError(f"{file}: {msg}")

    if c.suite not in STEP_LIMITS:
        bad(f"suite {c.suite!r} is not one of {sorted(STEP_LIMITS)}")
    if c.placement not in ("official", "sampled"):
        bad(f"placement {c.placement!r} is not 'official' or 'sampled'")
    starts = "placement_seeds" if c.sampled else "test_inits"
    if c.sampled and c.test_inits:
        bad("placement = 'sampled' starts from placement_seeds; test_inits must be empty")
    if not c.sampled and c.placement_seeds:
        bad("placement_seeds need placement = 'sampled'")
    if c.sampled and c.placement_split not in ("train", "val"):
        bad(f"placement_split {c.placement_split!r}: sampled placements are 'train' or 'val', never 'test'")
    if not c.tasks or not getattr(c, starts) or not c.seeds:
        bad(f"tasks, {starts} and seeds must each name at least one value")
    for name, xs in (("tasks", c.tasks), ("test_inits", c.test_inits), ("placement_seeds", c.placement_seeds),
                     ("seeds", c.seeds)):
        if len(set(xs)) != len(xs):
            bad(f"{name} has duplicates: {list(xs)}")
    if any(i < 0 or i >= 50 for i in c.test_inits):
        bad(f"test_inits must be official init indices 0..49, got {list(c.test_inits)}")
    if not c.checkpoints:
        bad("no [[checkpoints]]")
    if len({k.name for k in c.checkpoints}) != len(c.checkpoints):
        bad("checkpoint names must be unique")
    d = c.decision
    for r in d.rules:
        if r not in RULES:
            bad(f"decision.rules: unknown rule {r!r} (known: {RULES})")
    if d.K < 1:
        bad("decision.K must be >= 1")
    if d.fallback not in FALLBACKS:
        bad(f"decision.fallback {d.fallback!r} is not one of {FALLBACKS}")
    if d.prefix_steps < 1:
        bad("decision.prefix_steps must be >= 1")
    if c.protocol.gripper not in GRIPPER_MODES:
        bad(f"protocol.gripper {c.protocol.gripper!r} is not one of {list(GRIPPER_MODES)}")
    if not c.decision.noise_scale >= 0.0:
        bad(f"decision.noise_scale {c.decision.noise_scale} must be >= 0")
    if not math.isfinite(c.decision.ensemble_m):
        bad(f"decision.ensemble_m {c.decision.ensemble_m} must be finite")
    if not 0.0 <= c.protocol.gripper_threshold < 1.0:
        bad(f"protocol.gripper_threshold {c.protocol.gripper_threshold} is not in [0, 1)")
    if c.protocol.mask_condition not in ("none", "oracle", "corrupt"):
        bad(f"protocol.mask_condition {c.protocol.mask_condition!r} is not one of {MASK_CONDITIONS}")
    needs_cal = CALIBRATED_RULES & set(d.rules)
    if needs_cal and not c.calibration:
        bad(f"rules {sorted(needs_cal)} need a calibration file (key 'calibration'; make one with "
            f"`srwm-eval calibrate {file}`)")


def load_run_config(path: str | Path) -> RunConfig:
    path = Path(path)
    file = str(path)
    data = read_toml(path, "run config", RunConfigError)
    cfg = build_dataclass(RunConfig, data, "run", file, RunConfigError, internal=("path", "root"))
    base = path.resolve().parent
    # registered configs (data_manifests/runs/*.toml) resolve paths from the repository root
    root = base.parents[1] if base.name == "runs" and base.parent.name == "data_manifests" else base
    cfg = dataclasses.replace(cfg, path=file, root=str(root))
    _validate(cfg, file)
    return cfg


# -------------------------------------------------------------------------------- calibration

def load_calibration(path: str | Path, run: RunConfig | None = None) -> Calibration:
    """Read a calibration JSON (``records.calibration.read_calibration``: sampled validation placements only);
    with `run`, refuse one of another suite or K, or one that does not calibrate each of its checkpoints."""
    file = str(path)
    try:
        cal = read_calibration(path)
    except CalibrationError as e:
        raise RunConfigError(str(e)) from None
    if run is not None:
        if cal.suite != run.suite:
            raise RunConfigError(f"{file}: calibrated on suite {cal.suite!r}, run {run.path} is {run.suite!r}")
        if cal.K != run.decision.K:
            raise RunConfigError(f"{file}: calibrated with K={cal.K}, run {run.path} has K={run.decision.K}")
        for ck in run.checkpoints:
            if (ck.calibration or ck.name) not in cal.generators:
                raise RunConfigError(f"{file}: no calibration for checkpoint {ck.name!r}")
    return cal


__all__ = ["CALIBRATED_RULES", "STEP_LIMITS", "STEP_LIMIT_SOURCE", "WAIT_STEPS", "RULES", "MASK_CONDITIONS", "FALLBACKS",
           "RunConfigError", "CheckpointEntry", "DecisionConfig", "ProtocolConfig", "ValidationConfig",
           "RunConfig", "GeneratorCalibration", "Calibration", "load_run_config", "load_calibration",
           "write_calibration"]
