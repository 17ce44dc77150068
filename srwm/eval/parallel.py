"""Run a registered evaluation: plan, skip what is done, fan out over datatrove shards (``eval.sweep``).

``evaluate(cfg, out, workers, resume, video, executor=)`` writes the run manifest (JSON through
``records`` and an MCAP copy), runs every missing rollout in shards on the local, Slurm or Ray
executor, then the derived best-fixed rows (a one-rank finishing stage, so that on Slurm it runs on
the cluster after the rollouts). A shard that fails on every attempt (or whose rank never finishes) is
named in the run manifest's ``failed_shards`` (JSON and MCAP) before ``ShardsIncomplete`` is raised
(``record_failed_shards``; srwm-eval exits 3, as a build with failed shards does). ``calibrate(cfg, out)`` runs the fixed streams and the selector on
validation episodes from sampled placements and writes the calibration file a test run reads (best
fixed ID, eta, call budget).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from srwm.executors import ExecutorSpec
from srwm.records import outcomes as R
from srwm.eval.protocol import (CALIBRATED_RULES, Calibration, GeneratorCalibration, RunConfig, RunConfigError,
                                load_calibration, write_calibration)
from srwm.eval.rules import Rule, best_fixed_from_validation, eta_from_validation
from srwm.eval.runner import LOGS_SUBDIR, RUNS_SUBDIR, Job, derived_records, plan_jobs, run_manifest
from srwm.eval.sweep import run_sweep

MCAP_NAME = "run_manifest.mcap"
ROLLOUT_TOPIC = "/srwm/rollouts"
FAILED_TOPIC = "/srwm/failed_shards"


class RunDirError(ValueError):
    pass


def _execute(cfg, cal, jobs: list[Job], out: Path, workers: int, video: bool, stage: str, envs=None,
             spec: ExecutorSpec | None = None, finish=None, inits_per_shard: int | None = None,
             on_incomplete=None) -> dict:
    """`jobs` in datatrove shards (``sweep.run_sweep``): `spec`'s executor, or `workers` local processes."""
    return run_sweep(cfg, cal, jobs, out, spec or ExecutorSpec(workers=workers), video, envs, stage,
                     inits_per_shard, finish, on_incomplete)


def _todo(jobs: list[Job], out: Path) -> list[Job]:
    return [j for j in jobs if not (out / RUNS_SUBDIR / f"{j.key}{R.ROLLOUTS_SUFFIX}").exists()]


def _check_run_dir(cfg: RunConfig, out: Path, resume: bool) -> None:
    man = out / R.MANIFEST_NAME
    if man.exists():
        old = R.read_manifest(man)
        if old.run_config_sha256 != cfg.hash():
            raise RunDirError(f"{out}: holds run {old.run_id!r} of another run config "
                              f"({old.run_config_sha256[:12]} != {cfg.hash()[:12]}); use a new --out")
        if not resume and any((out / RUNS_SUBDIR).glob(f"*{R.ROLLOUTS_SUFFIX}")):
            raise RunDirError(f"{out}: has finished rollouts; pass --resume to continue it")


def write_mcap_manifest(path: Path, cfg: RunConfig, manifest: R.RunManifest, rows: list[R.RolloutRecord]) -> None:
    """MCAP copy of the run manifest: run config TOML + manifest JSON attached, flat metadata, one
    message per finished rollout (its record as JSON) and one per failed shard (``FAILED_TOPIC``)."""
    import dataclasses

    from mcap.writer import Writer

    from srwm.atomic import atomic_path

    now = time.time_ns()
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="srwm", library="srwm-eval")
        w.add_attachment(now, now, "run_manifest.json", "application/json",
                         json.dumps(dataclasses.asdict(manifest), sort_keys=True, default=str).encode())
        if cfg.path and Path(cfg.path).is_file():
            w.add_attachment(now, now, "run_config.toml", "application/toml", Path(cfg.path).read_bytes())
        flat = {"run_id": manifest.run_id, "run_config_sha256": manifest.run_config_sha256,
                "git_commit": manifest.git_commit, "suite": cfg.suite, "tasks": ",".join(map(str, cfg.tasks)),
                "test_inits": ",".join(map(str, cfg.test_inits)), "placement": cfg.placement,
                "placement_seeds": ",".join(map(str, cfg.placement_seeds)), "env_seeds": ",".join(map(str, cfg.seeds)),
                "rules": ",".join(cfg.decision.rules), "K": str(cfg.decision.K),
                "noise_seed_base": str(cfg.decision.noise_seed), "call_budget": str(manifest.call_budget),
                "step_limit": str(cfg.step_limit), "protocol": cfg.protocol_note(),
                **{f"checkpoint.{k}": v for k, v in manifest.checkpoints.items()},
                **{f"package.{k}": v for k, v in manifest.package_versions.items()}}
        flat["failed_shards"] = str(len(manifest.failed_shards))
        w.add_metadata("srwm.eval", flat)
        sid = w.register_schema("srwm.RolloutRecord", "jsonschema", b'{"type":"object"}')
        ch = w.register_channel(ROLLOUT_TOPIC, "json", sid)
        for i, r in enumerate(rows):
            w.add_message(ch, log_time=i, publish_time=i, sequence=i,
                          data=json.dumps(dataclasses.asdict(r), default=str).encode())
        if manifest.failed_shards:  # one message a shard that failed, as the JSON manifest names it
            fid = w.register_schema("srwm.FailedShard", "jsonschema", b'{"type":"object"}')
            fch = w.register_channel(FAILED_TOPIC, "json", fid)
            for i, f in enumerate(manifest.failed_shards):
                w.add_message(fch, log_time=i, publish_time=i, sequence=i, data=json.dumps(f, default=str).encode())
        w.finish()


def _generator_ids(cfg: RunConfig, names=None) -> tuple[dict[str, str], dict[str, str]]:
    """checkpoint name -> sha256, variant (loads each generator once in this process); `names`: only these."""
    from srwm.eval.runner import load_entry

    shas, variants = {}, {}
    other = [r for r in cfg.decision.rules if r != "candidate0"]
    for ck in (c for c in cfg.checkpoints if names is None or c.name in names):
        g = load_entry(cfg, ck.name)
        if g.prefix_steps is not None and other:  # a LeRobot policy (eval.lerobot_policy)
            raise RunConfigError(f"{cfg.path}: checkpoint {ck.name!r} is a LeRobot policy ({g.variant}) with no "
                                 f"world model to score candidates, so only rule 'candidate0' runs it; the run "
                                 f"registers {other}: give it a run config of its own with rules = ['candidate0']")
        shas[ck.name], variants[ck.name] = g.sha256, g.variant
    return shas, variants


def evaluate(cfg: RunConfig, out: Path, workers: int = 1, resume: bool = False, video: bool = False,
             envs: dict | None = None, executor: ExecutorSpec | None = None,
             inits_per_shard: int | None = None, rules=None, checkpoints=None) -> dict:
    """Run (or continue) a registered run in `out`; `envs`: an optional caller-owned TaskEnv cache
    (one local worker only), see ``runner.run_group``; `executor`: datatrove's local (default, `workers`
    processes), Slurm or Ray executor; `inits_per_shard`: the init slice of a shard (default: all of a
    task's). With Slurm the stages are submitted, and the summary says so.

    `rules` / `checkpoints`: run the registered run in stages, only the rollouts of these registered rule
    and checkpoint names now (Candidate 0 of one model first, say), the rest by a later ``resume=True``
    into the same directory; the run config, its hash and every record are those of the whole run, and
    a table refuses the run until every registered rollout is there. A stage of rules that read no
    calibration runs before the calibration file exists."""
    out = Path(out)
    _check_run_dir(cfg, out, resume)
    stage_rules, stage_cks = cfg.stage(rules, checkpoints)
    cal = None
    if cfg.calibration and (stage_rules & CALIBRATED_RULES or Path(cfg.resolve(cfg.calibration)).exists()):
        cal = load_calibration(cfg.resolve(cfg.calibration), cfg)
    shas, variants = _generator_ids(cfg, stage_cks)
    if cal is not None:
        for ck in (c for c in cfg.checkpoints if c.name in stage_cks):
            want = cal.generators[ck.calibration or ck.name].checkpoint_sha256
            if want != shas[ck.name]:
                raise RunDirError(f"{cal.path}: calibrated on checkpoint {want[:16]}, run config's {ck.name!r} "
                                  f"is {shas[ck.name][:16]}")
    manifest = run_manifest(cfg, cal, shas, variants)
    if (out / R.MANIFEST_NAME).exists():  # an earlier stage's generators stay named (same run config hash)
        old = R.read_manifest(out / R.MANIFEST_NAME)
        # and so do the failed shards of the stages this launch does not run again
        kept = tuple(f for f in old.failed_shards if not _in_stage(f, stage_rules, stage_cks))
        manifest = dataclasses.replace(manifest, checkpoints={**old.checkpoints, **manifest.checkpoints},
                                       call_budget=manifest.call_budget if cal is not None else old.call_budget,
                                       failed_shards=kept)
    out.mkdir(parents=True, exist_ok=True)
    R.write_manifest(out / R.MANIFEST_NAME, manifest)
    # without the calibration best_fixed's stream is unknown; it is one of the fixed streams when those are registered
    registered = len(plan_jobs(cfg, cal, None if cal else set(cfg.decision.rules) - {"best_fixed"})[0])
    jobs, derived = plan_jobs(cfg, cal, stage_rules)
    jobs = [j for j in jobs if j.checkpoint in stage_cks]
    derived = {k: v for k, v in derived.items() if k in stage_cks}
    todo = _todo(jobs, out)
    t0 = time.time()
    report = _execute(cfg, cal, jobs, out, workers, video or cfg.video, "rollouts", envs, executor,
                      finish=(finish_run, (cfg, cal, str(out), manifest, derived)), inits_per_shard=inits_per_shard,
                      on_incomplete=(record_failed_shards, (cfg, str(out), manifest, variants)))
    rows = R.read_rollouts(sorted((out / RUNS_SUBDIR).glob(f"*{R.ROLLOUTS_SUFFIX}")))
    n_derived = sum(r.rule == R.BEST_FIXED for r in rows)
    return dict(jobs=len(jobs), registered=registered, ran=len(todo), skipped=len(jobs) - len(todo),
                derived=n_derived, rows=len(rows), wall_s=time.time() - t0, submitted=report["submitted"], shards=report["shards"],
                tasks=report["tasks"], stages=report["stages"])


def finish_run(cfg: RunConfig, cal, out: str, manifest: R.RunManifest, derived) -> int:
    """After every rollout: the derived best-fixed rows and the MCAP copy of the run manifest (one message
    per record). -> the number of derived rows."""
    out = Path(out)
    n = derived_records(out, derived, cal, cfg)
    rows = R.read_rollouts(sorted((out / RUNS_SUBDIR).glob(f"*{R.ROLLOUTS_SUFFIX}")))
    write_mcap_manifest(out / MCAP_NAME, cfg, manifest, rows)
    return n


def _in_stage(failed: dict, rules: set[str], checkpoints: set[str]) -> bool:
    """Whether a launch of these rules and checkpoints runs the failed shard again (a finishing step always)."""
    if failed.get("checkpoint") is None:
        return True
    return failed["checkpoint"] in checkpoints and bool({r.split(":")[0] for r in failed.get("rules", ())} & rules)


def record_failed_shards(cfg: RunConfig, out: str, manifest: R.RunManifest, variants: dict[str, str],
                         failed: list[dict]) -> None:
    """The run manifest (JSON and its MCAP copy, with the records written so far) naming the shards that did not
    finish (``sweep.name_failed_shards``), beside those of other stages it already named."""
    out = Path(out)
    failed = [dict(f, variant=variants.get(f.get("checkpoint"))) for f in failed]
    manifest = dataclasses.replace(manifest, failed_shards=tuple(manifest.failed_shards) + tuple(failed))
    R.write_manifest(out / R.MANIFEST_NAME, manifest)
    rows = R.read_rollouts(sorted((out / RUNS_SUBDIR).glob(f"*{R.ROLLOUTS_SUFFIX}")))
    write_mcap_manifest(out / MCAP_NAME, cfg, manifest, rows)


def calibrate(cfg: RunConfig, out: Path, workers: int = 1, envs: dict | None = None) -> Path:
    """Fixed streams 0..K-1 and the selector on sampled validation placements -> calibration JSON."""
    out = Path(out)
    v, d = cfg.validation, cfg.decision
    tasks = v.tasks or cfg.tasks
    shas, _ = _generator_ids(cfg)
    rules = [Rule("candidate0", 0)] + [Rule("fixed", k) for k in range(1, d.K)] + [Rule("selector")]
    vcfg = _validation_config(cfg)
    jobs = [Job(ck.name, t, s, 0, r, init_kind="sampled", split="val")
            for ck in cfg.checkpoints for t in tasks for s in v.placement_seeds for r in rules]
    _execute(vcfg, None, jobs, out, workers, False, "calibrate", envs)
    gens = {}
    for ck in cfg.checkpoints:
        mine = [j for j in jobs if j.checkpoint == ck.name]
        succ = {k: [] for k in range(d.K)}
        best_scores, clean = [], []  # clean: no predicted violation (calibration runs with eta = -inf)
        for j in mine:
            f = out / LOGS_SUBDIR / f"{j.key}.npz"
            rec = R.read_rollouts(out / RUNS_SUBDIR / f"{j.key}{R.ROLLOUTS_SUFFIX}")[0]
            if j.rule.stream is not None:
                succ[j.rule.stream].append(int(rec.success))
            else:
                with np.load(f) as z:
                    rps = [rp for rp in json.loads(str(z["replans"])) if rp["score"] is not None]
                best_scores += [rp["score"] for rp in rps]
                clean += [bool(rp["accepted"]) for rp in rps]
        k_best, rates = best_fixed_from_validation(succ)
        eta = eta_from_validation(best_scores, v.eta_quantile)
        passed = [c and s >= eta for s, c in zip(best_scores, clean)]
        gens[ck.calibration or ck.name] = GeneratorCalibration(
            best_fixed_id=k_best, eta=eta,
            max_generation_calls=d.K + v.repair_calls, checkpoint_sha256=shas[ck.name],
            validation_success=tuple(rates), validation_acceptance=float(np.mean(passed)),
            validation_no_violation=float(np.mean(clean)))
    dist = _min_distance(out, jobs)
    cal = Calibration(run=cfg.name, split="val", placement="sampled", suite=cfg.suite, tasks=tuple(tasks),
                      placement_seeds=tuple(v.placement_seeds), min_distance_to_official=dist, generators=gens,
                      K=d.K)
    path = Path(cfg.resolve(cfg.calibration)) if cfg.calibration else out / "calibration.json"
    write_calibration(cal, path)
    return path


def _validation_config(cfg: RunConfig) -> RunConfig:
    import dataclasses

    p = cfg.protocol
    if cfg.validation.step_limit:
        p = dataclasses.replace(p, step_limit=cfg.validation.step_limit)
    return dataclasses.replace(cfg, protocol=p, calibration="")


def _min_distance(out: Path, jobs: list[Job]) -> float:
    """Smallest distance of any validation placement to an official init state (from the rollout logs)."""
    best = float("inf")
    for j in jobs:
        with np.load(out / LOGS_SUBDIR / f"{j.key}.npz") as z:
            best = min(best, float(json.loads(str(z["meta"]))["distance_to_official"]))
    return best


__all__ = ["evaluate", "calibrate", "finish_run", "record_failed_shards", "write_mcap_manifest", "RunDirError",
           "MCAP_NAME", "ROLLOUT_TOPIC", "FAILED_TOPIC"]
