"""Data manifests: what a dataset is built from (`data_manifests/*.toml`).

A manifest is parsed into frozen dataclasses; any key the dataclasses do not declare
is an error naming the file and the key, so a typo never silently falls back to a
default. `Manifest.hash()` is the sha256 of the canonical JSON of the parsed values
(stable across comment / key-order edits of the file).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from srwm.confio import build_dataclass, config_hash, read_toml
from srwm.datasets.schema import CAMERA_KEYS, CONTROL_HZ, DEFAULT_NEGATIVE_TYPES, NEGATIVE_TYPES, SCHEMA_VERSION, SOURCES
from srwm.labeling.handover import HANDOVER_TRIGGERS
from srwm.records.calibration import CalibrationError, read_calibration


class ManifestError(ValueError):
    pass


@dataclass(frozen=True)
class TaskSelection:
    """Either a suite with task indices, or explicit BDDL files (with their init-state file)."""

    suite: str | None = None
    indices: tuple[int, ...] = ()
    bddl: str | None = None
    init_states: str | None = None  # .npz with "states"; default: the official file of `bddl`


PLACEMENTS = ("sampled", "official")
# a failed sampled episode is retried under seed + RETRY_SEED_STRIDE * r (r = 1, 2, ...), so a
# retry never lands on another listed seed: listed seeds must lie in [0, RETRY_SEED_STRIDE)
RETRY_SEED_STRIDE = 10_000


@dataclass(frozen=True)
class Splits:
    """Which episodes are built, per split. Frozen in the manifest, never chosen from outcomes.

    placement "sampled" (default): `train` / `val` are placement seeds -- LIBERO's own
    sampler (`env.seed(s); env.reset()`) draws each episode's scene and object poses.
    placement "official": `train` / `val` are official init-state indices (refused when
    `test` lists the same index). `test`: the official init-state indices kept for
    closed-loop testing (recorded in the dataset's metadata, never built into it).
    Source "hdf5": `train` / `val` are demo indices per file (the demo's own placement)."""

    placement: str = "sampled"
    train: tuple[int, ...] = (0,)
    val: tuple[int, ...] = ()
    test: tuple[int, ...] = ()


@dataclass(frozen=True)
class EpisodeConfig:
    per_init: int = 1  # episodes per init state / seed (repeats k use noise seed + k)
    max_steps: int = 600  # control steps per episode at most
    action_noise: float = 0.0  # std of Gaussian noise on executed expert actions (seeded)
    # a failed source episode (or one that raised) never becomes a positive: it is dropped,
    # recorded, and -- for sampled placements -- retried under the next seed. None: on for
    # the expert and deviation sources, off for stored HDF5 demos
    require_success: bool | None = None
    max_retries: int = 3  # retries of a failed sampled episode (seed + RETRY_SEED_STRIDE * r)
    release_tail: int = 20  # expert / deviation: steps to open and lift after a success with the gripper closed


@dataclass(frozen=True)
class NegativeConfig:
    anchors_per_episode: int = 2  # anchors sampled per type and episode
    chunk: int = 16  # control steps per negative action chunk
    segments: int = 4  # J: segment boundaries at which outcomes are recorded
    types: tuple[str, ...] = DEFAULT_NEGATIVE_TYPES
    execute: bool = True  # simulate each negative from the stored state
    #: no kinematic seam (labeling/negatives.py): steps no larger than the positive's, total variation
    #: matched to the positive's; False in builds registered before it (left out of their hash)
    match_kinematics: bool = False


@dataclass(frozen=True)
class HDF5Config:
    """Stored demos. Each file's BDDL (its `bddl_file_name`) selects the [[tasks]] entry it
    belongs to; for this source the split indices are demo indices (demo_<i>) per file."""

    paths: tuple[str, ...] = ()


@dataclass(frozen=True)
class DeviationConfig:
    """Deviation rollouts (one per episode, the kind cycling through `kinds`): the episodes
    of `source = "deviation"`, or -- with `seeds` -- a deviation / repair pool added to
    another source's episodes, from sampled placements under these seeds, in `split`."""

    kinds: tuple[str, ...] = ("noise", "early_release", "detour", "pause")
    start: int = 40  # expert steps before the deviation (early_release: earliest step)
    duration: int = 20
    scale: float = 0.5  # noise std (action units)
    repair_prefix: int = 10  # valid steps kept before the violation in the repair window
    seeds: tuple[int, ...] = ()  # extra deviation rollouts per task (sampled placements)
    split: str = "train"


#: decision rules a policy rollout may drive with (`srwm.eval.rules`); the repair rules read eta and the call
#: budget from a calibration that `srwm-eval calibrate` made on sampled validation placements
POLICY_RULES = ("candidate0", "random", "selector", "full_resampling", "suffix_repair")
POLICY_CALIBRATED_RULES = ("full_resampling", "suffix_repair")


@dataclass(frozen=True)
class PolicyRolloutConfig:
    """[policy_rollout]: the episodes of `source = "policy_rollout"`. A trained checkpoint drives from each
    sampled placement of [splits] under a decision rule (`srwm.eval`'s rollout code, the settings of a run
    config's [decision]) until the hand-over: after `handover_step` control steps, or as soon as the labeler
    sees one of the `handover_on` violations; the scripted expert then re-plans from the reached state and
    finishes the task. The policy's steps are the deviation pool, the expert's the repair pool (`suffix_start`
    = the hand-over). Left out of the manifest's hash while unset (earlier manifests keep theirs)."""

    checkpoint: str = ""  # a training run dir (its selection.json names the step) or a pretrained_model dir
    # or, instead of a checkpoint driving live: an srwm-eval run directory whose recorded rollouts (of `rule`,
    # one checkpoint, from these sampled placements and splits) are executed again up to the hand-over
    records: str = ""
    rule: str = "candidate0"
    K: int = 1
    prefix_steps: int = 8  # control steps executed per replan
    noise_scale: float = 1.0  # the FM sampler's initial noise scale
    noise_seed: int = 0  # base of the candidates' recorded noise seeds
    flow_steps: int = 0  # 0 = the model's default
    render_size: int = 0  # the policy's camera size; 0 = the checkpoint's training image size
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")  # what the policy observes
    handover_step: int = 0  # the policy drives at most this many control steps (0: until a violation)
    handover_on: tuple[str, ...] = ()  # HANDOVER_TRIGGERS that hand over as soon as they are seen
    stall_steps: int = 40  # "stalled": the hand moved less than 1 cm and no grasp / leaf changed for this long
    phase_backward_steps: int = 10  # "phase_backward": the labeler's phase stayed below the one it left this long
    wrong_contact_steps: int = 5  # "wrong_contact": both pads on an object no due leaf names, this long
    repair_prefix: int = 10  # policy steps kept before the hand-over in the repair window (context)
    # full_resampling / suffix_repair: the calibration JSON (`srwm-eval calibrate`) and the generator name in it
    # whose eta and call budget they use; its checkpoint must be this one (checked when the driver loads it).
    # A chunk that still fails acceptance safe-stops (the evaluator's default): the `stalled` trigger hands over
    calibration: str = ""
    calibration_generator: str = ""


@dataclass(frozen=True)
class Manifest:
    name: str
    tasks: tuple[TaskSelection, ...]
    source: str = "expert"
    description: str = ""
    label_schema_version: str = SCHEMA_VERSION
    fps: int = 10
    image_size: int = 64
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    seed: int = 0
    use_videos: bool = True
    fast_render: bool = True  # no shadows / reflections: the labels do not need them
    splits: Splits = field(default_factory=Splits)
    episodes: EpisodeConfig = field(default_factory=EpisodeConfig)
    negatives: NegativeConfig = field(default_factory=NegativeConfig)
    hdf5: HDF5Config = field(default_factory=HDF5Config)
    deviation: DeviationConfig = field(default_factory=DeviationConfig)
    policy_rollout: PolicyRolloutConfig = field(default_factory=PolicyRolloutConfig)
    # [expert]: overrides of the scripted expert's tuned constants (ExpertConfig field names);
    # part of the manifest, so of its hash in the dataset's provenance
    expert: dict = field(default_factory=dict)
    path: str = ""  # where it was loaded from (not part of the hash)
    root: str = ""  # what relative file paths are relative to (not part of the hash)

    @property
    def stride(self) -> int:
        return CONTROL_HZ // self.fps

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("path"), d.pop("root")
        if not d["negatives"]["match_kinematics"]:  # manifests from before the option hash as they did
            d["negatives"].pop("match_kinematics")
        if self.policy_rollout == PolicyRolloutConfig():  # likewise manifests from before policy rollouts
            d.pop("policy_rollout")
        else:  # and policy_rollout tables from before the phase_backward / wrong_contact triggers
            for k in ("phase_backward_steps", "wrong_contact_steps", "calibration", "calibration_generator", "records"):
                if d["policy_rollout"][k] == getattr(PolicyRolloutConfig(), k):
                    d["policy_rollout"].pop(k)
        return d

    def resolve(self, p: str | None) -> str | None:
        """A file path as written in the manifest, made absolute (relative to `root`)."""
        if p is None or Path(p).is_absolute():
            return p
        return str(Path(self.root) / p)

    def hash(self) -> str:
        return config_hash(self.to_dict(), compact=True)

    @property
    def require_success(self) -> bool:
        r = self.episodes.require_success
        return self.source in ("expert", "deviation", "policy_rollout") if r is None else bool(r)

    @property
    def placement(self) -> str:
        """How the built episodes are placed: "sampled", "official", or "demo" (HDF5)."""
        return "demo" if self.source == "hdf5" else self.splits.placement

    def init_splits(self) -> list[tuple[str, int]]:
        """(split, seed | init index | demo index) of every built episode (train, then val)."""
        return [(s, i) for s in ("train", "val") for i in getattr(self.splits, s)]


def _validate(m: Manifest, file: str) -> None:
    def bad(msg):
        raise ManifestError(f"{file}: {msg}")

    if m.source not in SOURCES:
        bad(f"source {m.source!r} is not one of {SOURCES}")
    if m.label_schema_version != SCHEMA_VERSION:
        bad(f"label_schema_version {m.label_schema_version!r} != this code's {SCHEMA_VERSION!r}")
    if m.fps <= 0 or CONTROL_HZ % m.fps:
        bad(f"fps {m.fps} must divide the {CONTROL_HZ} Hz control rate")
    for c in m.cameras:
        if c not in CAMERA_KEYS:
            bad(f"camera {c!r} is not one of {sorted(CAMERA_KEYS)}")
    if not m.tasks:
        bad("no [[tasks]]")
    for i, t in enumerate(m.tasks):
        if (t.suite is None) == (t.bddl is None):
            bad(f"tasks[{i}] needs exactly one of 'suite' (with 'indices') or 'bddl'")
        if t.suite is not None and not t.indices:
            bad(f"tasks[{i}] (suite {t.suite!r}) has no 'indices'")
        for p in (m.resolve(t.bddl), m.resolve(t.init_states)):
            if p is not None and not Path(p).is_file():
                bad(f"tasks[{i}]: file not found: {p}")
    if not m.init_splits():
        bad("[splits] names no train or val episode")
    if m.splits.placement not in PLACEMENTS:
        bad(f"splits.placement {m.splits.placement!r} is not one of {PLACEMENTS}")
    for s in ("train", "val", "test"):
        v = getattr(m.splits, s)
        if len(set(v)) != len(v):
            bad(f"splits.{s} lists an index twice")
        if any(i < 0 for i in v):
            bad(f"splits.{s}: negative index")
    seen = {}
    for s, i in m.init_splits():
        if i in seen:
            bad(f"{'seed' if m.placement == 'sampled' else 'index'} {i} is in both split {seen[i]!r} and {s!r}")
        seen[i] = s
    suites = sorted({t.suite or "(bddl)" for t in m.tasks})
    if m.placement == "official":
        for s, i in m.init_splits():
            if i in m.splits.test:
                bad(f"official init index {i} of {', '.join(suites)} is in the {s} pool and in the test list "
                    f"(splits.test): official test inits are for closed-loop testing only")
    if m.placement == "sampled":
        seeds = [("splits." + s, i) for s, i in m.init_splits()] + [("deviation.seeds", i) for i in m.deviation.seeds]
        for where, i in seeds:
            if i >= RETRY_SEED_STRIDE:
                bad(f"{where}: seed {i} >= {RETRY_SEED_STRIDE} (retries use seed + {RETRY_SEED_STRIDE} * r)")
    if m.deviation.seeds:
        if m.source == "hdf5":
            bad("deviation.seeds adds sampled deviation rollouts; not with source 'hdf5'")
        if m.deviation.split not in ("train", "val"):
            bad(f"deviation.split {m.deviation.split!r} must be 'train' or 'val'")
        other = set(m.splits.val if m.deviation.split == "train" else m.splits.train)
        clash = sorted(set(m.deviation.seeds) & other) if m.placement == "sampled" else []
        if clash:
            bad(f"deviation.seeds: seed {clash[0]} is also a placement of the other split")
    if m.episodes.max_retries < 0:
        bad("episodes.max_retries must be >= 0")
    for t in m.negatives.types:
        if t not in NEGATIVE_TYPES:
            bad(f"negatives.types: unknown type {t!r} (known: {NEGATIVE_TYPES})")
    if "near_miss" in m.negatives.types and m.source != "policy_rollout":
        bad(f"negatives.types: 'near_miss' is made from policy rollouts that failed (source 'policy_rollout'); "
            f"this manifest's source is {m.source!r}")
    if m.negatives.segments < 1 or m.negatives.chunk < m.negatives.segments:
        bad("negatives: need 1 <= segments <= chunk")
    if m.negatives.chunk % m.negatives.segments:
        bad(f"negatives: chunk {m.negatives.chunk} is not a whole number of {m.negatives.segments} segments")
    if m.source == "hdf5":
        if not m.hdf5.paths:
            bad("source 'hdf5' needs [hdf5] paths")
        for p in map(m.resolve, m.hdf5.paths):
            if not Path(p).is_file():
                bad(f"hdf5.paths: file not found: {p}")
        if m.episodes.per_init != 1:
            bad("source 'hdf5' replays each stored demo once: episodes.per_init must be 1")
    elif m.hdf5.paths:
        bad(f"[hdf5] paths given but source is {m.source!r}")
    if m.source == "deviation" or m.deviation.seeds:
        from srwm.labeling.sources.deviation import DEVIATION_KINDS

        if not m.deviation.kinds:
            bad("deviation.kinds is empty")
        for k in m.deviation.kinds:
            if k not in DEVIATION_KINDS:
                bad(f"deviation.kinds: unknown kind {k!r} (known: {DEVIATION_KINDS})")
    _validate_policy(m, bad)
    if m.episodes.release_tail < 0:
        bad("episodes.release_tail must be >= 0")
    from srwm.labeling.sources.expert import ExpertConfig

    try:
        ExpertConfig.from_dict(m.expert)
    except ValueError as e:
        bad(f"[expert]: {e}")


def _validate_policy(m: Manifest, bad) -> None:
    p = m.policy_rollout
    if m.source != "policy_rollout":
        if p != PolicyRolloutConfig():
            bad(f"[policy_rollout] given but source is {m.source!r}")
        return
    if bool(p.checkpoint) == bool(p.records):
        bad("source 'policy_rollout' needs one of policy_rollout.checkpoint (a training run dir or a pretrained_model "
            "dir) and policy_rollout.records (an srwm-eval run directory)")
    if p.checkpoint and not Path(m.resolve(p.checkpoint)).exists():
        bad(f"policy_rollout.checkpoint: not found: {m.resolve(p.checkpoint)}")
    if m.splits.placement != "sampled":
        bad("source 'policy_rollout' starts from sampled placements (splits.placement = 'sampled'), never from "
            "official init states")
    if p.rule not in POLICY_RULES:
        bad(f"policy_rollout.rule {p.rule!r} is not one of {POLICY_RULES}")
    if p.records:  # the recorded rollouts carry their own K, eta and budget
        if p.calibration or p.calibration_generator:
            bad("policy_rollout.calibration drives a checkpoint live; records were calibrated when they ran")
        _validate_policy_records(m, p, bad)
    elif p.rule in ("random", "selector", *POLICY_CALIBRATED_RULES) and p.K < 2:
        bad(f"policy_rollout.rule {p.rule!r} chooses among K candidates: K must be >= 2, got {p.K}")
    elif p.rule in POLICY_CALIBRATED_RULES:
        _validate_policy_calibration(m, p, bad)
    elif p.calibration or p.calibration_generator:
        bad(f"policy_rollout.calibration is read by {POLICY_CALIBRATED_RULES} only, not by rule {p.rule!r}")
    if p.K < 1 or p.prefix_steps < 1:
        bad("policy_rollout: K and prefix_steps must be >= 1")
    if not p.noise_scale >= 0.0:
        bad(f"policy_rollout.noise_scale {p.noise_scale} must be >= 0")
    for c in p.cameras:
        if c not in CAMERA_KEYS:
            bad(f"policy_rollout.cameras: {c!r} is not one of {sorted(CAMERA_KEYS)}")
    for t in p.handover_on:
        if t not in HANDOVER_TRIGGERS:
            bad(f"policy_rollout.handover_on: unknown trigger {t!r} (known: {HANDOVER_TRIGGERS})")
    if p.handover_step < 0 or p.stall_steps < 1 or p.repair_prefix < 0:
        bad("policy_rollout: handover_step and repair_prefix must be >= 0, stall_steps >= 1")
    if p.phase_backward_steps < 1 or p.wrong_contact_steps < 1:
        bad("policy_rollout: phase_backward_steps and wrong_contact_steps must be >= 1")
    if not p.handover_step and not p.handover_on:
        bad("policy_rollout: no hand-over: give handover_step and / or handover_on")
    if p.handover_step >= m.episodes.max_steps:
        bad(f"policy_rollout.handover_step {p.handover_step} leaves the expert nothing of episodes.max_steps "
            f"{m.episodes.max_steps}")


def _validate_policy_records(m: Manifest, p: PolicyRolloutConfig, bad) -> None:
    """The records a build replays: an srwm-eval run with no rollout from an official (test) init state, and,
    for every task and placement of [splits], one `rule` rollout of one checkpoint from that sampled placement
    in the same split."""
    from srwm.records import outcomes as R

    root = Path(m.resolve(p.records))
    files = sorted((root / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}"))
    if not files:
        bad(f"policy_rollout.records: {root} holds no rollout records (rollouts/*{R.ROLLOUTS_SUFFIX})")
    try:
        recs = R.read_rollouts(files)
    except R.RecordError as e:
        bad(f"policy_rollout.records: {e}")
    official = [r for r in recs if r.init_kind == "official"]
    if official:
        bad(f"policy_rollout.records: {root} holds {len(official)} rollouts from official init states "
            f"(e.g. {official[0].suite} task {official[0].task_index} init {official[0].init_index}): test inits "
            "never enter a training build")
    mine = [r for r in recs if r.rule == p.rule]
    shas = {r.checkpoint_sha256 for r in mine}
    if len(shas) > 1:
        bad(f"policy_rollout.records: {root} holds {p.rule} rollouts of {len(shas)} checkpoints; one a build")
    have = {(r.suite, r.task_index, r.init_index): r.split for r in mine}
    for t in m.tasks:
        if t.suite is None:
            bad(f"policy_rollout.records: tasks given as BDDL files ({t.bddl}); records name suite tasks")
        for i in t.indices:
            for split, seeds in (("train", m.splits.train), ("val", m.splits.val)):
                for seed in seeds:
                    got = have.get((t.suite, i, seed))
                    if got is None:
                        bad(f"policy_rollout.records: {root} has no {p.rule} rollout of {t.suite} task {i} from "
                            f"sampled placement {seed} (the manifest's {split} split)")
                    if got != split:
                        bad(f"policy_rollout.records: the rollout of {t.suite} task {i} from placement {seed} is of "
                            f"split {got!r}, the manifest has that placement in {split!r}")


def _validate_policy_calibration(m: Manifest, p: PolicyRolloutConfig, bad) -> None:
    """The calibration a repair rule reads: made on sampled validation placements of this suite, with this K,
    naming the generator (its checkpoint hash is compared with the driver's checkpoint when it loads)."""
    if not p.calibration or not p.calibration_generator:
        bad(f"policy_rollout.rule {p.rule!r} needs policy_rollout.calibration (a calibration JSON from "
            "`srwm-eval calibrate`) and policy_rollout.calibration_generator (the generator name in it)")
        return
    try:  # the file's own admissibility (sampled validation placements), as the evaluator reads it
        cal = read_calibration(m.resolve(p.calibration))
    except CalibrationError as e:
        bad(f"policy_rollout.calibration: {e}")
        return
    if cal.K != p.K:
        bad(f"policy_rollout.calibration: {cal.path} was calibrated with K={cal.K}, the policy rollout has K={p.K}")
    suites = {t.suite for t in m.tasks}
    if cal.suite not in suites:
        bad(f"policy_rollout.calibration: {cal.path} is of suite {cal.suite!r}, the manifest's tasks are "
            f"{sorted(suites)}")
    if p.calibration_generator not in cal.generators:
        bad(f"policy_rollout.calibration_generator {p.calibration_generator!r} is not in {cal.path} "
            f"(it has {sorted(cal.generators)})")


def load_manifest(path: str | Path) -> Manifest:
    path = Path(path)
    file = str(path)
    data = read_toml(path, "manifest file", ManifestError)
    m = build_dataclass(Manifest, data, "manifest", file, ManifestError, internal=("path", "root"), top="manifest")
    # relative file paths: relative to the repository root for registered manifests
    # (data_manifests/*.toml), else to the manifest's own folder
    base = path.resolve().parent
    root = base.parent if base.name == "data_manifests" else base
    m = dataclasses.replace(m, path=file, root=str(root))
    _validate(m, file)
    return m


__all__ = ["PLACEMENTS", "RETRY_SEED_STRIDE", "Manifest", "ManifestError", "TaskSelection", "Splits", "EpisodeConfig", "NegativeConfig",
           "HDF5Config", "DeviationConfig", "PolicyRolloutConfig", "HANDOVER_TRIGGERS", "POLICY_RULES",
           "load_manifest"]
