"""`srwm-demo`: the README's main job on a small embedded default.

Parses the default LIBERO task's BDDL file into its TaskSpec, runs a short labeled
rollout from an official init state in the real simulator, and writes the TaskSpec
and the per-frame labels under `--out` (default `outputs/demo`).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

DEFAULT_SUITE, DEFAULT_TASK = "libero_object", 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="srwm-demo", description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default=DEFAULT_SUITE)
    ap.add_argument("--task", type=int, default=DEFAULT_TASK)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--out", default="outputs/demo")
    args = ap.parse_args(argv)

    from srwm.labeling.cli import format_taskspec
    from srwm.labeling.rollout_demo import run_demo_rollout
    from srwm.labeling.sim.env import task_ref

    ref = task_ref(args.suite, args.task)
    print(f"== srwm-label parse {ref.bddl_path}")
    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.fixtures import resolve_fixture_joints

    spec = resolve_fixture_joints(parse_bddl(ref.bddl_path))
    print(format_taskspec(spec))
    print(f"\n== labeled rollout ({args.steps} steps, init state 0)")
    rec = run_demo_rollout(ref.bddl_path, init_index=0, steps=args.steps)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        (Path(tmp) / "taskspec.json").write_text(spec.to_json(indent=2))
        np.savez_compressed(Path(tmp) / "labels.npz", states=np.stack(rec.states), **rec.labels().arrays())
        for name in ("taskspec.json", "labels.npz"):
            os.replace(Path(tmp) / name, out / name)
    print(f"\noutputs: {out.resolve()}/taskspec.json, {out.resolve()}/labels.npz")
    print(json.dumps({"frames": len(rec.frames), "task": spec.language}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
