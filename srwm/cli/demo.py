"""`srwm-demo`: the README's main job on a small embedded default.

1. parse the default task's BDDL file into its TaskSpec and print it;
2. run the scripted expert on it in the real simulator and print its per-frame labels;
3. build the `smoke` data manifest (scripted expert from a LIBERO-sampled placement, LeRobot v3
   dataset + provenance.mcap) and print `srwm-label inspect` of it;
4. train the `cpu` SR-WM on it for a bounded minute or two (`data_manifests/train/smoke_cpu.toml`);
5. calibrate on a sampled validation placement and evaluate it in closed loop under every decision
   rule of Table 1 on one official test init with a short step limit (`data_manifests/runs/demo.toml`);
6. print the Table 1 that `srwm-tables` makes of those records;
then print where the outputs are (under `--out`, default `outputs/demo`). Re-running resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import srwm

DEFAULT_SUITE, DEFAULT_TASK = "libero_spatial", 0
REPO_MANIFESTS = Path(srwm.__file__).resolve().parents[1] / "data_manifests"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="srwm-demo", description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default=DEFAULT_SUITE)
    ap.add_argument("--task", type=int, default=DEFAULT_TASK)
    ap.add_argument("--manifest", default=str(REPO_MANIFESTS / "smoke.toml"))
    ap.add_argument("--out", default="outputs/demo")
    ap.add_argument("--train-minutes", type=float, default=1.5, help="wall-clock bound of step 4")
    args = ap.parse_args(argv)

    from srwm.datasets.inspect import plot_episode, summary
    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import build_dataset
    from srwm.labeling.bddl import parse_bddl
    from srwm.cli.label import format_taskspec
    from srwm.labeling.fixtures import resolve_fixture_joints
    from srwm.labeling.rollout_demo import run_demo_rollout
    from srwm.labeling.sim.env import task_ref

    out = Path(args.out)
    ref = task_ref(args.suite, args.task)
    print(f"== 1. srwm-label parse {ref.bddl_path}")
    print(format_taskspec(resolve_fixture_joints(parse_bddl(ref.bddl_path))))

    print("\n== 2. scripted expert, labels every 10th frame")
    run_demo_rollout(ref.bddl_path, init_index=0, every=10)

    manifest = load_manifest(args.manifest)
    dataset = out / "datasets" / manifest.name
    print(f"\n== 3. srwm-label build {args.manifest} --out {dataset}")
    if (dataset / "meta" / "info.json").exists():
        print(f"(reusing the complete build at {dataset})")
    else:
        build_dataset(manifest, dataset, resume=True)
    print(summary(dataset))
    plot = plot_episode(dataset, 0, out / f"{manifest.name}_episode0.png")

    run = _train(dataset, out / "train", args.train_minutes)
    eval_dir = _evaluate(run, out / "eval")
    from srwm.eval.tables import table1_for_runs

    print(f"\n== 6. srwm-tables {eval_dir} --from-runs --tables 1")
    print(table1_for_runs([eval_dir], out_dir=eval_dir / "tables"))

    print("\noutputs:")
    print(f"  dataset     {dataset.resolve()}  (LeRobot v3; provenance.mcap, negatives.parquet inside)")
    print(f"  label plot  {Path(plot).resolve()}")
    print(f"  checkpoint  {(run.last_checkpoint or run.run_dir).resolve()}")
    if run.curves:
        print(f"  curves      {Path(run.curves).resolve()}")
    print(f"  eval        {eval_dir.resolve()}  (rollouts/*.parquet, run_manifest.json + .mcap)")
    print(f"  table 1     {(eval_dir / 'tables').resolve()}")
    print("At this size (one episode, a minute of CPU training) closed-loop success is expected to be 0;")
    print("the real runs are data_manifests/train/libero_object50_srwm_cpu.toml (its selected checkpoint is committed in")
    print("checkpoints/libero_object50_srwm_cpu) and data_manifests/runs/libero_object50_test.toml.")
    return 0


def _train(dataset: Path, run_dir: Path, minutes: float):
    from srwm.train.config import load_train_config
    from srwm.train.loop import train

    cfg_file = REPO_MANIFESTS / "train" / "smoke_cpu.toml"
    print(f"\n== 4. srwm-train --train-config {cfg_file} --data {dataset} --out {run_dir} --max-minutes {minutes}")
    cfg = load_train_config(cfg_file, data=[str(dataset)], max_minutes=minutes)
    res = train(cfg, run_dir, resume=(run_dir / "checkpoints").exists())
    print(f"{res.status} at step {res.step}; selected on {cfg.val_split}: "
          f"{'none eligible' if res.selected_step is None else f'step {res.selected_step}'}")
    return res


def _evaluate(run, eval_dir: Path) -> Path:
    import dataclasses

    from srwm.eval.parallel import calibrate, evaluate
    from srwm.eval.protocol import load_run_config

    run_file = REPO_MANIFESTS / "runs" / "demo.toml"
    cfg = load_run_config(run_file)
    ck = dataclasses.replace(cfg.checkpoints[0], path=str(Path(run.run_dir).resolve()))
    cal_file = (eval_dir / "calibration.json").resolve()
    cfg = dataclasses.replace(cfg, checkpoints=(ck,), calibration=str(cal_file))
    print(f"\n== 5. srwm-eval calibrate {run_file} (sampled validation placement), then srwm-eval {run_file}")
    print(cfg.protocol_note())
    from srwm.eval.parallel import RunDirError

    if not cal_file.exists():
        calibrate(cfg, eval_dir / "calibration")
    try:
        s = evaluate(cfg, eval_dir / "run", resume=True)
    except RunDirError:  # an older demo's run (another checkpoint): start it again
        import shutil

        shutil.rmtree(eval_dir)
        calibrate(cfg, eval_dir / "calibration")
        s = evaluate(cfg, eval_dir / "run")
    print(f"{s['ran']} rollouts run, {s['skipped']} already done, {s['rows']} records")
    return eval_dir / "run"


if __name__ == "__main__":
    raise SystemExit(main())
