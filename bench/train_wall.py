"""Where a real `srwm-train` run's wall time goes, against `bench/train_step.py`'s step in the same run.

    python bench/train_wall.py --data outputs/data/libero_object_task0_mem
    python bench/train_wall.py --data DATASET --train-config data_manifests/train/X.toml --steps 300 --threads 2

Runs `srwm-train` as a user does (a subprocess on a built dataset, the registered train config,
``--max-steps N``), then reads the run's logs: wall seconds per step over the whole run (the
figure a user waits for), split into the loader's wait (``data_s``), the step's compute
(``compute_s``: forward, losses, backward, optimiser), validation, checkpointing and plotting
(per validation), and what is left (logging, progress). In the same run, with the same
batch and thread count, `bench/train_step.py`'s isolated step (synthetic inputs of the
windows' shapes, the same trainer step) gives the baseline. Target (issue 21 item 4): the run's
wall per step <= 1.5 x the bench's step on an idle machine. Exits 1 when missed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET = 1.5
HERE = Path(__file__).resolve().parent


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_training(args, out: Path) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, "-m", "srwm.cli.train", "--data", *args.data, "--out", str(out), "--max-steps", str(args.steps),
           "--batch-size", str(args.batch), "--device", "cpu"]
    if args.train_config:
        cmd += ["--train-config", args.train_config]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode:
        print(r.stderr[-3000:], file=sys.stderr)
        raise SystemExit(2)
    train = _rows(out / "logs" / "train.jsonl")
    val = _rows(out / "logs" / "val.jsonl")
    # the loop's wall clock at its last row (a validation ends the run, after the last training row)
    steps, wall = train[-1]["step"], max([train[-1]["seconds"]] + [v["seconds"] for v in val if "seconds" in v])
    rows = [r for r in train if "compute_s" in r and r["step"] > 1]  # logged steps, the first one's warm-up left out
    per = {k: statistics.fmean(r[k] for r in rows) for k in ("data_s", "compute_s")}
    vals = {k: sum(v.get(k, 0.0) for v in val) for k in ("validate_s", "checkpoint_s", "plot_s")}
    return dict(steps=steps, wall=wall, per_step=wall / steps, validations=len(val), **per, **vals)


def run_bench(args) -> float:
    cmd = [sys.executable, str(HERE / "train_step.py"), "--variant", args.variant, "--batch", str(args.batch),
           "--threads", str(args.threads), "--steps", "20", "--warmup", "5"]
    r = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)}, capture_output=True, text=True)
    if r.returncode:
        print(r.stderr[-3000:], file=sys.stderr)
        raise SystemExit(2)
    return json.loads(r.stdout.strip().splitlines()[-1])["wall_ms"] / 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="built dataset(s) (srwm-label build)")
    p.add_argument("--train-config", default=None, help="a registered train config (its cadence, val size)")
    p.add_argument("--variant", default="srwm")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="keep the run here (default: a temporary folder)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or Path(tmp) / "run")
        base = run_bench(args)
        run = run_training(args, out)
        base = min(base, run_bench(args))  # before and after: the quieter of the two
    ratio = run["per_step"] / base
    other = run["wall"] - run["steps"] * (run["data_s"] + run["compute_s"]) - run["validate_s"] - run["checkpoint_s"] - run["plot_s"]
    print(f"srwm-train {args.variant}, batch {args.batch}, {args.threads} thread(s), {run['steps']} steps, "
          f"{run['validations']} validations")
    print(f"  wall per step      {run['per_step'] * 1e3:8.1f} ms   (whole run {run['wall']:.1f} s)")
    print(f"  loader wait        {run['data_s'] * 1e3:8.1f} ms / step (mean of the logged steps)")
    print(f"  step compute       {run['compute_s'] * 1e3:8.1f} ms / step (mean of the logged steps)")
    for k in ("validate_s", "checkpoint_s", "plot_s"):
        print(f"  {k[:-2]:<18} {run[k]:8.1f} s in all ({run[k] / run['wall'] * 100:.0f}% of the run)")
    print(f"  other              {other:8.1f} s in all (logging, progress, epoch starts; estimated from the means)")
    print(f"bench/train_step.py step: {base * 1e3:.1f} ms (same batch, threads)")
    ok = ratio <= TARGET
    print(f"ratio run wall per step / bench step: {ratio:.2f}  target <= {TARGET}  {'ok' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
