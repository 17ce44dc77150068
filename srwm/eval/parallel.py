"""Run a registered evaluation: plan, skip what is done, fan out over processes, show progress.

``evaluate(cfg, out, workers, resume, video)`` writes the run manifest (JSON through
``records`` and an MCAP copy), runs every missing rollout, then the derived
best-fixed rows. ``calibrate(cfg, out)`` runs the fixed streams and the selector on
validation episodes from sampled placements and writes the calibration file a test
run reads (best fixed ID, eta, call budget).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from srwm.records import outcomes as R
from srwm.eval.protocol import Calibration, GeneratorCalibration, RunConfig, load_calibration, write_calibration
from srwm.eval.rules import Rule, best_fixed_from_validation, eta_from_validation
from srwm.eval.runner import (LOGS_SUBDIR, RUNS_SUBDIR, Job, derived_records, plan_jobs, run_group,
                              run_manifest)

MCAP_NAME = "run_manifest.mcap"
ROLLOUT_TOPIC = "/srwm/rollouts"


class RunDirError(ValueError):
    pass


def _groups(jobs: list[Job]) -> list[tuple[str, int, list[Job]]]:
    """Jobs per (checkpoint, task), ordered task-major so that the generators of one task finish
    together (an interrupted run leaves paired cells, not one generator's tasks)."""
    out: dict[tuple[str, int], list[Job]] = {}
    for j in jobs:
        out.setdefault((j.checkpoint, j.task), []).append(j)
    order = {ck: i for i, ck in enumerate(dict.fromkeys(j.checkpoint for j in jobs))}
    keys = sorted(out, key=lambda k: (k[1], order[k[0]]))
    return [(ck, t, out[(ck, t)]) for ck, t in keys]


def _execute(cfg, cal, jobs: list[Job], out: Path, workers: int, video: bool, desc: str, envs=None) -> None:
    groups = _groups(jobs)
    bar = tqdm(total=len(jobs), desc=desc, unit="rollout")
    if workers <= 1 or len(groups) == 1:
        class _Q:  # progress straight to the bar
            def put(self, item):
                bar.update(1)
                bar.set_postfix_str(item[0][-30:])

        for ck, t, js in groups:
            run_group((cfg, cal, ck, t, js, str(out), video, _Q(), envs))
        bar.close()
        return
    ctx = mp.get_context("spawn")  # EGL and torch do not survive a fork
    with ctx.Manager() as mgr:
        q = mgr.Queue()
        with ctx.Pool(min(workers, len(groups))) as pool:
            res = pool.map_async(run_group, [(cfg, cal, ck, t, js, str(out), video, q, None) for ck, t, js in groups])
            seen = 0
            while seen < len(jobs):
                if res.ready() and q.empty():
                    break
                try:
                    key, _ = q.get(timeout=1.0)
                except Exception:
                    continue
                seen += 1
                bar.update(1)
                bar.set_postfix_str(key[-30:])
            res.get()  # re-raises a worker's exception
    bar.close()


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
    message per finished rollout (its record as JSON)."""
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
        w.add_metadata("srwm.eval", flat)
        sid = w.register_schema("srwm.RolloutRecord", "jsonschema", b'{"type":"object"}')
        ch = w.register_channel(ROLLOUT_TOPIC, "json", sid)
        for i, r in enumerate(rows):
            w.add_message(ch, log_time=i, publish_time=i, sequence=i,
                          data=json.dumps(dataclasses.asdict(r), default=str).encode())
        w.finish()


def _generator_ids(cfg: RunConfig) -> tuple[dict[str, str], dict[str, str]]:
    """checkpoint name -> sha256, variant (loads each generator once in this process)."""
    from srwm.eval.policy import load_generator

    shas, variants = {}, {}
    for ck in cfg.checkpoints:
        g = load_generator(cfg.resolve(ck.path))
        shas[ck.name], variants[ck.name] = g.sha256, g.variant
    return shas, variants


def evaluate(cfg: RunConfig, out: Path, workers: int = 1, resume: bool = False, video: bool = False,
             envs: dict | None = None) -> dict:
    """Run (or continue) a registered run in `out`; `envs`: an optional caller-owned TaskEnv cache
    (single process only), see ``runner.run_group``."""
    out = Path(out)
    _check_run_dir(cfg, out, resume)
    cal = load_calibration(cfg.resolve(cfg.calibration), cfg) if cfg.calibration else None
    shas, variants = _generator_ids(cfg)
    if cal is not None:
        for ck in cfg.checkpoints:
            want = cal.generators[ck.calibration or ck.name].checkpoint_sha256
            if want != shas[ck.name]:
                raise RunDirError(f"{cal.path}: calibrated on checkpoint {want[:16]}, run config's {ck.name!r} "
                                  f"is {shas[ck.name][:16]}")
    manifest = run_manifest(cfg, cal, shas, variants)
    out.mkdir(parents=True, exist_ok=True)
    R.write_manifest(out / R.MANIFEST_NAME, manifest)
    jobs, derived = plan_jobs(cfg, cal)
    todo = _todo(jobs, out)
    t0 = time.time()
    if todo:
        _execute(cfg, cal, todo, out, workers, video or cfg.video, cfg.name, envs)
    n_derived = derived_records(out, derived, cal, cfg)
    rows = R.read_rollouts(sorted((out / RUNS_SUBDIR).glob(f"*{R.ROLLOUTS_SUFFIX}")))
    write_mcap_manifest(out / MCAP_NAME, cfg, manifest, rows)
    return dict(jobs=len(jobs), ran=len(todo), skipped=len(jobs) - len(todo), derived=n_derived,
                rows=len(rows), wall_s=time.time() - t0)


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
    todo = _todo(jobs, out)
    if todo:
        _execute(vcfg, None, todo, out, workers, False, f"{cfg.name} calibrate", envs)
    gens = {}
    for ck in cfg.checkpoints:
        mine = [j for j in jobs if j.checkpoint == ck.name]
        succ = {k: [] for k in range(d.K)}
        best_scores = []
        for j in mine:
            f = out / LOGS_SUBDIR / f"{j.key}.npz"
            rec = R.read_rollouts(out / RUNS_SUBDIR / f"{j.key}{R.ROLLOUTS_SUFFIX}")[0]
            if j.rule.stream is not None:
                succ[j.rule.stream].append(int(rec.success))
            else:
                with np.load(f) as z:
                    best_scores += [rp["score"] for rp in json.loads(str(z["replans"])) if rp["score"] is not None]
        k_best, rates = best_fixed_from_validation(succ)
        gens[ck.calibration or ck.name] = GeneratorCalibration(
            best_fixed_id=k_best, eta=eta_from_validation(best_scores, v.eta_quantile),
            max_generation_calls=d.K + v.repair_calls, checkpoint_sha256=shas[ck.name],
            validation_success=tuple(rates))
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


__all__ = ["evaluate", "calibrate", "write_mcap_manifest", "RunDirError", "MCAP_NAME", "ROLLOUT_TOPIC"]
