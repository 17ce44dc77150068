"""`srwm-demo`: the README's main job on a small embedded default.

1. parse the default task's BDDL file into its TaskSpec and print it;
2. run the scripted expert on it in the real simulator and print its per-frame labels;
3. build the `smoke` data manifest (scripted expert, LeRobot v3 dataset + provenance.mcap)
   and print `srwm-label inspect` of it;
then print where the outputs are (under `--out`, default `outputs/demo`).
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
    build_dataset(manifest, dataset, resume=True)
    print(summary(dataset))
    plot = plot_episode(dataset, 0, out / f"{manifest.name}_episode0.png")

    print("\noutputs:")
    print(f"  dataset     {dataset.resolve()}  (LeRobot v3; provenance.mcap, negatives.parquet inside)")
    print(f"  label plot  {Path(plot).resolve()}")
    print("next: srwm-label inspect DATASET --episode 0 --plot OUT.png; training is not built yet")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
