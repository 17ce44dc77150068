"""Outcome records: the one schema srwm-eval writes, srwm-train's validation log uses and srwm-tables reads.

Three row kinds, each a frozen dataclass stored as one parquet file per write (atomic: temp file + rename):

- ``RolloutRecord``     one closed-loop rollout (``*.rollouts.parquet``), written by srwm-eval;
- ``ValidationRecord``  one validation evaluation of a training run (``*.validation.parquet``), by srwm-train;
- ``TrainCostRecord``   one cost measurement repetition for Table 7 (``*.cost.parquet``);

plus the ``RunManifest`` of a run (``run_manifest.json``): what was registered before the run (its run config,
task/init/seed lists, rules, budget) and where it ran. srwm-tables reads only these files; every field it needs
to refuse a table (selection split, init kind, hardware, seeds) is therefore stored on each row, not inferred.

Reading validates every row: a wrong type, an unknown enum value or a missing column raises ``RecordError``
naming the file, the row and the field. The schema version is stored in each file's metadata and on each row.

Why one module of this size: the schema is one contract (one version number, one validated reader and
writer for every row kind); splitting it by row kind would put that contract in four places.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from srwm.atomic import atomic_path

RECORD_SCHEMA_VERSION = 1

ROLLOUTS_SUFFIX = ".rollouts.parquet"
VALIDATION_SUFFIX = ".validation.parquet"
COST_SUFFIX = ".cost.parquet"
MANIFEST_NAME = "run_manifest.json"
FAILED_SHARD_KEYS = ("stage", "shard", "reason", "attempts")  # what every RunManifest.failed_shards entry names

# Decision rules (paper Table 1, "Candidate Accounting"). Oracle@K is not a rule that runs: srwm-tables derives it
# per init as the max over the fixed-stream outcomes k < K (stream 0 is Candidate 0).
CANDIDATE0 = "candidate0"
FIXED = "fixed"  # always executes candidate `candidate_id`
BEST_FIXED = "best_fixed"  # the fixed id chosen on validation (`candidate_id` says which)
RANDOM = "random"
SELECTOR = "selector"
FULL_RESAMPLING = "full_resampling"  # selector + full-chunk resampling
SUFFIX_REPAIR = "suffix_repair"  # selector + violation-aware suffix repair
RULES = (CANDIDATE0, FIXED, BEST_FIXED, RANDOM, SELECTOR, FULL_RESAMPLING, SUFFIX_REPAIR)

INIT_KINDS = ("official", "sampled")  # official LIBERO init states (test) | placements from LIBERO's sampler
SPLITS = ("train", "val", "test")
MASK_CONDITIONS = ("none", "soft", "corrupt", "oracle")
SUITES = ("libero_object", "libero_spatial", "libero_goal", "libero_10", "libero_90")


class RecordError(ValueError):
    """A record file or row that does not match the schema; the message names file, row and field."""


def _enum(*values: str, optional: bool = False) -> dict:
    return {"choices": values, "optional": optional}


@dataclass(frozen=True)
class RolloutRecord:
    """One closed-loop rollout: a (run, variant, rule, K, suite, task, init, env seed, mask condition) cell."""

    run_id: str
    checkpoint_sha256: str
    variant: str  # model variant of the generator (srwm, lewm_fm, slots_fm, ladder names, ...)
    rule: str = field(metadata=_enum(*RULES))
    K: int
    suite: str
    task_index: int
    task_name: str
    init_index: int
    env_seed: int
    success: bool
    steps: int  # control steps executed after the no-op wait
    step_limit: int
    generation_calls: int  # every FM call, extra repair/resampling calls included
    call_budget: int  # registered max FM generation calls per replan, the first K included (0 = none recorded);
    # srwm-tables refuses rows with generation_calls > call_budget * replans
    replans: int
    candidate_id: int | None = None  # executed stream for fixed / best_fixed
    candidate_noise_seeds: tuple[int, ...] = ()
    init_kind: str = field(default="official", metadata=_enum(*INIT_KINDS))
    split: str = field(default="test", metadata=_enum(*SPLITS))
    wait_steps: int = 10
    clips: int = 0
    fallbacks: int = 0
    safe_stops: int = 0
    repairs: int = 0
    stale_observations: int = 0
    first_violation_segment: int | None = None  # earliest predicted violation of the first flagged replan
    first_violation_step: int | None = None  # control step (after the wait) of that replan
    latency_mean_ms: float | None = None  # per-replan latency summary (model time, warm)
    latency_p50_ms: float | None = None
    latency_p95_ms: float | None = None
    latency_max_ms: float | None = None
    effective_candidates: float | None = None  # mean distinct candidates per replan after δ_dup collapse
    hardware: str = ""
    mask_condition: str = field(default="none", metadata=_enum(*MASK_CONDITIONS))
    # On what split each choice was made (None = this rule has no such choice). "test" is recorded truthfully
    # and refused by srwm-tables.
    checkpoint_selection_split: str | None = field(default="val", metadata=_enum(*SPLITS, optional=True))
    threshold_selection_split: str | None = field(default=None, metadata=_enum(*SPLITS, optional=True))
    fixed_id_selection_split: str | None = field(default=None, metadata=_enum(*SPLITS, optional=True))
    wall_time_s: float | None = None
    record_schema_version: int = RECORD_SCHEMA_VERSION

    def key(self) -> tuple:
        """What makes a rollout unique: two rows with one key are a duplicated run."""
        return (self.run_id, self.variant, self.rule, self.candidate_id, self.K, self.mask_condition,
                self.suite, self.task_index, self.init_index, self.env_seed)

    def check(self) -> None:
        _check_common(self)
        if self.rule in (FIXED, BEST_FIXED) and self.candidate_id is None:
            raise RecordError(f"candidate_id: rule {self.rule!r} needs the executed candidate id")
        if self.candidate_id is not None and not 0 <= self.candidate_id < self.K:
            raise RecordError(f"candidate_id: {self.candidate_id} is outside 0..K-1 (K={self.K})")
        if self.K < 1:
            raise RecordError(f"K: must be >= 1, got {self.K}")
        if not 0 <= self.steps <= self.step_limit:
            raise RecordError(f"steps: {self.steps} is outside 0..step_limit ({self.step_limit})")
        for name in ("generation_calls", "call_budget", "replans", "clips", "fallbacks", "safe_stops", "repairs",
                     "stale_observations", "wait_steps", "task_index", "init_index"):
            if getattr(self, name) < 0:
                raise RecordError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.candidate_noise_seeds and len(self.candidate_noise_seeds) != self.K:
            raise RecordError(f"candidate_noise_seeds: {len(self.candidate_noise_seeds)} seeds for K={self.K}")


@dataclass(frozen=True)
class ValidationRecord:
    """Validation metrics of one training run at one evaluation step (paper Tables 3 and 4)."""

    run_id: str
    variant: str
    seed: int
    step: int
    epoch: int
    split: str = field(default="val", metadata=_enum(*SPLITS))
    checkpoint_sha256: str | None = None
    selected: bool = False  # True on the row of the checkpoint the run accepted/selected
    role_error: float | None = None
    shuffle_gap: float | None = None  # mean S(A+) - S(A-)
    rank_acc: float | None = None  # fraction in [0, 1]
    binding_acc: float | None = None
    relation_auroc: float | None = None
    phase_macro_f1: float | None = None
    fm_action_error: float | None = None
    mask_condition: str = field(default="none", metadata=_enum(*MASK_CONDITIONS))
    n_windows: int = 0
    n_pairs: int = 0
    n_episodes: int = 0
    record_schema_version: int = RECORD_SCHEMA_VERSION

    def key(self) -> tuple:
        return (self.run_id, self.step, self.split, self.mask_condition)

    def check(self) -> None:
        _check_common(self)
        for name in ("rank_acc", "binding_acc", "relation_auroc", "phase_macro_f1"):
            v = getattr(self, name)
            if v is not None and not (0.0 <= v <= 1.0 or math.isnan(v)):
                raise RecordError(f"{name}: a fraction in [0, 1] is expected, got {v}")


@dataclass(frozen=True)
class TrainCostRecord:
    """One repetition of a cost measurement of a model (paper Table 7: mean ± std over repetitions)."""

    run_id: str
    variant: str
    repeat: int
    params_total: int
    params_trainable: int
    hardware: str
    precision: str = "fp32"
    train_batch_size: int = 32
    infer_batch_size: int = 1
    warmup_replans: int = 100
    K: int = 4
    peak_train_memory_gb: float | None = None
    train_step_ms: float | None = None
    generation_ms: float | None = None  # None: the model has no generator (world model only)
    scoring_ms: float | None = None
    checkpoint_sha256: str | None = None  # the checkpoint whose module was counted and timed
    record_schema_version: int = RECORD_SCHEMA_VERSION

    def key(self) -> tuple:
        return (self.run_id, self.variant, self.repeat)

    def check(self) -> None:
        _check_common(self)
        if not 0 <= self.params_trainable <= self.params_total:
            raise RecordError(f"params_trainable: {self.params_trainable} not in 0..params_total ({self.params_total})")


@dataclass(frozen=True)
class RunManifest:
    """What a run registered before it ran, and where it ran (stored as ``run_manifest.json`` in the run dir).

    ``run_config`` is the parsed registered run config (``data_manifests/runs/*.toml``) itself, so a table can
    be built from what was registered rather than from whatever records are on disk.

    srwm-tables reads: ``run_id`` (a run id seen in two manifests is a duplicated run), ``checkpoints``
    (variant -> sha256; records carrying another hash are refused), ``init_indices`` (test rollouts on an init
    not registered here are refused), and, for ``table1_for_runs``, ``suite``, ``tasks``, ``env_seeds``,
    ``rules``, ``K`` and ``mask_conditions``, which become that table's expectation.

    ``failed_shards``: the evaluation shards that raised on every attempt (or whose rank never finished) in the
    last launch, as srwm-eval names them (stage, shard, checkpoint, variant, task, inits, rules, rank, attempts,
    retries spent, the exception text, the failure file); srwm-tables reports each as a missing-record reason.
    Empty for a run whose every shard finished; a relaunch that finishes them rewrites it empty.
    """

    run_id: str
    kind: str = field(metadata=_enum("eval", "train", "cost"))
    run_config_path: str
    run_config_sha256: str
    run_config: dict[str, Any]
    checkpoints: dict[str, str]  # variant -> checkpoint sha256
    suite: str | None = None
    tasks: tuple[int, ...] = ()
    init_indices: dict[str, list[int]] = field(default_factory=dict)  # str(task index) -> registered test inits
    env_seeds: tuple[int, ...] = ()
    candidate_noise_seeds: tuple[int, ...] = ()
    rules: tuple[str, ...] = ()
    K: tuple[int, ...] = ()
    call_budget: int | None = None
    step_limit: int | None = None
    mask_conditions: tuple[str, ...] = ("none",)
    package_versions: dict[str, str] = field(default_factory=dict)
    git_commit: str = ""
    hardware: str = ""
    created_utc: str = ""
    failed_shards: tuple[dict[str, Any], ...] = ()
    record_schema_version: int = RECORD_SCHEMA_VERSION

    def check(self) -> None:
        _check_common(self)
        for r in self.rules:
            if r not in RULES:
                raise RecordError(f"rules: unknown rule {r!r} (known: {', '.join(RULES)})")
        for i, f in enumerate(self.failed_shards):
            lacking = [k for k in FAILED_SHARD_KEYS if k not in f]
            if lacking:
                raise RecordError(f"failed_shards[{i}]: lacks {', '.join(lacking)}")


# ----------------------------------------------------------------------------------------------- validation


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _base(tp) -> tuple[Any, bool]:
    """(underlying type, optional?) of an annotation such as ``int | None``."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0], True
    return tp, False


def _check_value(name: str, tp, value) -> None:
    base, optional = _base(tp)
    if value is None:
        if not optional:
            raise RecordError(f"{name}: is required (got null)")
        return
    origin = typing.get_origin(base)
    if origin is tuple:
        if not isinstance(value, tuple):
            raise RecordError(f"{name}: a tuple is expected, got {type(value).__name__}")
        inner = typing.get_args(base)[0]
        for v in value:
            _check_value(f"{name}[]", inner, v)
        return
    if origin in (dict, list):
        if not isinstance(value, origin):
            raise RecordError(f"{name}: a {origin.__name__} is expected, got {type(value).__name__}")
        return
    if base is bool:
        ok = isinstance(value, (bool, np.bool_))
    elif base is int:
        ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    elif base is float:
        ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    elif base is str:
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        raise RecordError(f"{name}: {base.__name__} expected, got {type(value).__name__} {value!r}")


def _check_common(rec) -> None:
    hints = _hints(type(rec))
    for f in dataclasses.fields(rec):
        value = getattr(rec, f.name)
        _check_value(f.name, hints[f.name], value)
        choices = f.metadata.get("choices")
        if choices and value is not None and value not in choices:
            raise RecordError(f"{f.name}: {value!r} is not one of {', '.join(choices)}")
    for name in ("run_id", "variant", "checkpoint_sha256", "task_name", "suite", "run_config_sha256"):
        if name in hints and not _base(hints[name])[1] and getattr(rec, name) == "":
            raise RecordError(f"{name}: must not be empty")
    if rec.record_schema_version != RECORD_SCHEMA_VERSION:
        raise RecordError(f"record_schema_version: {rec.record_schema_version}, this code reads "
                          f"{RECORD_SCHEMA_VERSION}")


# ----------------------------------------------------------------------------------------------- parquet


def _arrow_type(tp) -> pa.DataType:
    base, _ = _base(tp)
    if typing.get_origin(base) is tuple:
        return pa.list_(_arrow_type(typing.get_args(base)[0]))
    return {bool: pa.bool_(), int: pa.int64(), float: pa.float64(), str: pa.string()}[base]


def arrow_schema(cls) -> pa.Schema:
    """The parquet schema of a row class (nullable exactly where the field is optional)."""
    hints = _hints(cls)
    return pa.schema([pa.field(f.name, _arrow_type(hints[f.name]), nullable=_base(hints[f.name])[1])
                      for f in dataclasses.fields(cls)])


def _atomic_write(path: Path, write) -> Path:
    with atomic_path(path) as tmp:
        write(tmp)
    return Path(path)


def _write_rows(path: Path, cls, records: Sequence, suffix: str) -> Path:
    path = Path(path)
    if not path.name.endswith(suffix):
        raise RecordError(f"{path}: a {cls.__name__} file must be named *{suffix}")
    records = list(records)
    seen: dict[tuple, int] = {}
    for i, r in enumerate(records):
        if not isinstance(r, cls):
            raise RecordError(f"{path}: row {i} is a {type(r).__name__}, not a {cls.__name__}")
        try:
            r.check()
        except RecordError as e:
            raise RecordError(f"{path}: row {i} ({cls.__name__}): {e}") from None
        k = r.key()
        if k in seen:
            raise RecordError(f"{path}: rows {seen[k]} and {i} are the same {cls.__name__} {k}")
        seen[k] = i
    schema = arrow_schema(cls).with_metadata({"srwm.kind": cls.__name__,
                                              "srwm.record_schema_version": str(RECORD_SCHEMA_VERSION)})
    columns = {f.name: [_to_arrow(getattr(r, f.name)) for r in records] for f in dataclasses.fields(cls)}
    table = pa.table(columns, schema=schema)
    return _atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def _to_arrow(v):
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_rows(paths: Path | str | Iterable[Path | str], cls, suffix: str) -> list:
    if isinstance(paths, (str, Path)):
        paths = [paths]
    hints = _hints(cls)
    out = []
    for path in map(Path, paths):
        if not path.is_file():
            raise RecordError(f"{path}: no such {cls.__name__} file")
        try:
            table = pq.read_table(path)
        except Exception as e:  # pyarrow raises several types for a corrupt file
            raise RecordError(f"{path}: not a readable parquet file ({e})") from None
        meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        kind = meta.get("srwm.kind")
        if kind != cls.__name__:
            raise RecordError(f"{path}: holds {kind or 'no srwm records'}, expected {cls.__name__}")
        version = meta.get("srwm.record_schema_version")
        if version != str(RECORD_SCHEMA_VERSION):
            raise RecordError(f"{path}: record schema version {version}, this code reads {RECORD_SCHEMA_VERSION}")
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in table.column_names]
        if missing:
            raise RecordError(f"{path}: missing field(s) {', '.join(missing)}")
        cols = {n: table.column(n).to_pylist() for n in names}
        for i in range(table.num_rows):
            kw = {}
            for n in names:
                v = cols[n][i]
                if isinstance(v, list) and typing.get_origin(_base(hints[n])[0]) is tuple:
                    v = tuple(v)
                kw[n] = v
            try:
                rec = cls(**kw)
                rec.check()
            except (RecordError, TypeError) as e:
                raise RecordError(f"{path}: row {i}: {e}") from None
            out.append(rec)
    return out


def write_rollouts(path: Path | str, records: Sequence[RolloutRecord]) -> Path:
    """Validate and write rollout rows atomically to ``path`` (``*.rollouts.parquet``)."""
    return _write_rows(Path(path), RolloutRecord, records, ROLLOUTS_SUFFIX)


def read_rollouts(paths: Path | str | Iterable[Path | str]) -> list[RolloutRecord]:
    """Read and validate rollout rows from one or several files (in file order)."""
    return _read_rows(paths, RolloutRecord, ROLLOUTS_SUFFIX)


def write_validation(path: Path | str, records: Sequence[ValidationRecord]) -> Path:
    return _write_rows(Path(path), ValidationRecord, records, VALIDATION_SUFFIX)


def read_validation(paths: Path | str | Iterable[Path | str]) -> list[ValidationRecord]:
    return _read_rows(paths, ValidationRecord, VALIDATION_SUFFIX)


def append_validation(path: Path | str, records: Sequence[ValidationRecord]) -> Path:
    """Add rows to a validation log (rewritten atomically; a row whose key already exists is refused)."""
    path = Path(path)
    old = read_validation(path) if path.exists() else []
    return write_validation(path, [*old, *records])


def write_costs(path: Path | str, records: Sequence[TrainCostRecord]) -> Path:
    return _write_rows(Path(path), TrainCostRecord, records, COST_SUFFIX)


def read_costs(paths: Path | str | Iterable[Path | str]) -> list[TrainCostRecord]:
    return _read_rows(paths, TrainCostRecord, COST_SUFFIX)


# ----------------------------------------------------------------------------------------------- manifest


def write_manifest(path: Path | str, manifest: RunManifest) -> Path:
    """Write ``manifest`` as JSON (``run_manifest.json``; a directory gets that name inside it)."""
    path = Path(path)
    if path.is_dir() or path.suffix != ".json":
        path = path / MANIFEST_NAME
    try:
        manifest.check()
    except RecordError as e:
        raise RecordError(f"{path}: {e}") from None
    data = dataclasses.asdict(manifest)
    if not data["failed_shards"]:  # a run without failures writes the manifest it wrote before the field
        del data["failed_shards"]
    text = json.dumps(data, indent=2, sort_keys=True, default=_json_default)
    return _atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def read_manifest(path: Path | str) -> RunManifest:
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RecordError(f"{path}: no run manifest") from None
    except json.JSONDecodeError as e:
        raise RecordError(f"{path}: not valid JSON ({e})") from None
    hints = _hints(RunManifest)
    names = {f.name for f in dataclasses.fields(RunManifest)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise RecordError(f"{path}: unknown field(s) {', '.join(unknown)}")
    for n, v in list(data.items()):
        if isinstance(v, list) and typing.get_origin(_base(hints[n])[0]) is tuple:
            data[n] = tuple(v)
    try:
        m = RunManifest(**data)
        m.check()
    except (RecordError, TypeError) as e:
        raise RecordError(f"{path}: {e}") from None
    return m


# ----------------------------------------------------------------------------------------------- discovery


@dataclass
class RecordFiles:
    """The record files found under some run directories (sorted, so table builds are deterministic)."""

    rollouts: list[Path] = field(default_factory=list)
    validation: list[Path] = field(default_factory=list)
    costs: list[Path] = field(default_factory=list)
    manifests: list[Path] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.rollouts or self.validation or self.costs or self.manifests)


def find_records(run_dirs: Path | str | Iterable[Path | str]) -> RecordFiles:
    """All record files under ``run_dirs`` (recursively). A missing directory is an error, not an empty set."""
    if isinstance(run_dirs, (str, Path)):
        run_dirs = [run_dirs]
    found = RecordFiles()
    seen: set[Path] = set()  # a dir given twice (or inside another given one) is not a duplicated run
    for d in map(Path, run_dirs):
        if not d.exists():
            raise RecordError(f"{d}: no such run directory")
        files = [d] if d.is_file() else sorted(p for p in d.rglob("*") if p.is_file())
        for p in files:
            if p.name.startswith(".") or p.resolve() in seen:
                continue  # temp files of an interrupted atomic write; files already found
            seen.add(p.resolve())
            if p.name.endswith(ROLLOUTS_SUFFIX):
                found.rollouts.append(p)
            elif p.name.endswith(VALIDATION_SUFFIX):
                found.validation.append(p)
            elif p.name.endswith(COST_SUFFIX):
                found.costs.append(p)
            elif p.name == MANIFEST_NAME:
                found.manifests.append(p)
    return found


def latency_summary(samples_ms: Sequence[float]) -> dict[str, float | None]:
    """The per-replan latency fields of a ``RolloutRecord`` from raw per-replan samples (ms)."""
    if len(samples_ms) == 0:
        return {"latency_mean_ms": None, "latency_p50_ms": None, "latency_p95_ms": None, "latency_max_ms": None}
    a = np.asarray(samples_ms, dtype=float)
    return {"latency_mean_ms": float(a.mean()), "latency_p50_ms": float(np.percentile(a, 50)),
            "latency_p95_ms": float(np.percentile(a, 95)), "latency_max_ms": float(a.max())}


__all__ = [
    "RECORD_SCHEMA_VERSION", "ROLLOUTS_SUFFIX", "VALIDATION_SUFFIX", "COST_SUFFIX", "MANIFEST_NAME", "FAILED_SHARD_KEYS",
    "CANDIDATE0", "FIXED", "BEST_FIXED", "RANDOM", "SELECTOR", "FULL_RESAMPLING", "SUFFIX_REPAIR", "RULES",
    "INIT_KINDS", "SPLITS", "MASK_CONDITIONS", "SUITES", "RecordError",
    "RolloutRecord", "ValidationRecord", "TrainCostRecord", "RunManifest", "RecordFiles",
    "write_rollouts", "read_rollouts", "write_validation", "read_validation", "append_validation",
    "write_costs", "read_costs", "write_manifest", "read_manifest", "find_records", "latency_summary",
    "arrow_schema",
]
