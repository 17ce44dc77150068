"""Learning curves from closed-loop validation: success against training steps and demonstrations per task.

    python scripts/learning_curve.py outputs/train/libero_object50_srwm_cpu_d5 \\
        outputs/train/libero_object50_srwm_cpu_d20 outputs/train/libero_object50_srwm_cpu --out outputs/curves/libero_object50

Each run directory must hold a `selection.json` written by `srwm-eval select` (every kept eligible
checkpoint's success on the registered sampled validation placements); its `train_config.json`
gives the demonstrations per task (`demos_per_task`, None = every one of the build's, read from the
build's records). Writes OUT.md and OUT.csv (one row per run and step: demonstrations per task, step,
success, rollouts, the validation run config) and OUT.png (success against steps, one line per run;
success against demonstrations per task at each step all runs share). Refuses a run whose selection
was not made by closed-loop validation.

`--records RUN=EVAL_DIR` adds points from an `srwm-eval run` on the same validation set without a
selection (a run's checkpoints before its selection's `min_step`, e.g. `runs/libero_object50_curve_d50.toml`):
each rollout is matched to RUN's checkpoint by its weights' sha256, and must be Candidate 0 on a sampled
validation placement.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path


def _demos(run: Path, cfg: dict, given: int | None = None) -> int:
    n = cfg.get("demos_per_task")
    if n is not None:
        return int(n)
    if given is not None:  # --demos: the build is not on this machine (a committed run directory)
        return given
    counts: dict = {}
    for root in cfg.get("data", []):
        path = Path(root) / "meta" / "srwm_episodes.jsonl"
        if not path.is_absolute():
            path = Path.cwd() / path
        if not path.is_file():
            raise SystemExit(f"{run}: trained on every demonstration of {root}, whose {path.name} is not here: "
                             f"build it, or give the count with --demos {run.name}=N")
        for line in path.read_text().splitlines():
            r = json.loads(line)
            if line.strip() and r.get("pool") == "expert" and r.get("split") == "train":
                counts[r["task_index"]] = counts.get(r["task_index"], 0) + 1
    if not counts:
        raise SystemExit(f"{run}: no train expert episodes found in {cfg.get('data')}")
    return min(counts.values())


def read_run(run: Path, demos: int | None = None) -> list[dict]:
    try:
        sel = json.loads((run / "selection.json").read_text())
        cfg = json.loads((run / "train_config.json").read_text())["config"]
    except FileNotFoundError as e:
        raise SystemExit(f"{run}: {e.filename} missing (train with srwm-train, then run srwm-eval select)") from None
    if sel.get("selected_by") != "closed_loop_validation":
        raise SystemExit(f"{run}/selection.json: selected by {sel.get('selected_by')!r}, not by "
                         "closed-loop validation (run srwm-eval select first)")
    demos = _demos(run, cfg, demos)
    return [dict(run=run.name, variant=cfg.get("variant"), demos_per_task=demos, step=int(s),
                 success=float(c["success"]), n=int(c["n"]), validation=sel["validation"]["run_config"])
            for s, c in sorted(sel["candidates"].items(), key=lambda kv: int(kv[0]))]


def read_records(run: Path, eval_dir: Path, demos: int | None = None) -> list[dict]:
    """Rows for `run` (a training run directory) from the validation rollouts in `eval_dir` whose checkpoint is
    one of `run`'s, matched by the weights' sha256 as `srwm-eval select` matches them."""
    from srwm.eval.policy import weights_sha256
    from srwm.records import outcomes as R

    try:
        cfg = json.loads((run / "train_config.json").read_text())["config"]
    except FileNotFoundError as e:
        raise SystemExit(f"{run}: {e.filename} missing (not an srwm-train run directory)") from None
    files = sorted((eval_dir / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}"))
    if not files:
        raise SystemExit(f"{eval_dir}: no rollout records (rollouts/*{R.ROLLOUTS_SUFFIX}); run srwm-eval run first")
    manifest = R.read_manifest(eval_dir / "run_manifest.json")
    steps = {weights_sha256(str(d / "pretrained_model")): int(d.name)
             for d in sorted((run / "checkpoints").glob("[0-9]*")) if (d / "pretrained_model").is_dir()}
    cells: dict[int, list] = {}
    for r in R.read_rollouts(files):
        if r.checkpoint_sha256 not in steps:
            continue
        if (r.init_kind, r.split, r.rule) != ("sampled", "val", "candidate0"):
            raise SystemExit(f"{eval_dir}: rollout {r.task_index}/{r.init_index} of {run.name} is {r.rule} on "
                             f"{r.init_kind} {r.split} starts; the curve reads Candidate 0 on sampled validation "
                             "placements only")
        cells.setdefault(steps[r.checkpoint_sha256], []).append(r.success)
    if not cells:
        raise SystemExit(f"{eval_dir}: no rollout of a checkpoint of {run}")
    demos = _demos(run, cfg, demos)
    return [dict(run=run.name, variant=cfg.get("variant"), demos_per_task=demos, step=s,
                 success=sum(v) / len(v), n=len(v), validation=manifest.run_config_path)
            for s, v in sorted(cells.items())]


def write(rows: list[dict], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    steps = sorted({r["step"] for r in rows})
    runs = sorted({(r["demos_per_task"], r["run"]) for r in rows})
    variant = {r["run"]: r["variant"] for r in rows}
    cell = {(r["run"], r["step"]): r for r in rows}
    lines = ["| run | demos / task | " + " | ".join(f"step {s}" for s in steps) + " |",
             "|---|---|" + "---|" * len(steps)]
    for d, name in runs:
        vals = [f"{100 * cell[(name, s)]['success']:.0f}% ({cell[(name, s)]['n']})" if (name, s) in cell else ""
                for s in steps]
        lines.append(f"| {name} | {d} | " + " | ".join(vals) + " |")
    out.with_suffix(".md").write_text("Closed-loop validation success (rollouts)\n\n" + "\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for d, name in runs:
        mine = [r for r in rows if r["run"] == name]
        a.plot([r["step"] for r in mine], [100 * r["success"] for r in mine], marker="o",
               label=f"{variant[name]}, {d} demos/task")
    a.set_xlabel("training step")
    a.set_ylabel("validation success (%)")
    a.legend()
    # one line per (variant, step) that every run of the variant kept; a variant with one demos count has no line
    shared = []
    for v in sorted(set(variant.values()), key=str):
        mine = [(d, name) for d, name in runs if variant[name] == v]
        if len({d for d, _ in mine}) < 2:
            continue
        for s in steps:
            if all((name, s) in cell for _, name in mine):
                shared.append(s)
                b.plot([d for d, _ in mine], [100 * cell[(name, s)]["success"] for _, name in mine], marker="o",
                       label=f"{v}, step {s}")
    if not shared:
        b.text(0.5, 0.5, "one demonstrations count per variant:\nno curve over demonstrations yet",
               ha="center", va="center", transform=b.transAxes)
    b.set_xscale("log")
    b.set_xlabel("demonstrations per task")
    b.set_ylabel("validation success (%)")
    if shared:
        b.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="srwm-train run directories after srwm-eval select")
    p.add_argument("--out", required=True, help="output path without suffix (.md, .csv, .png are written)")
    p.add_argument("--demos", action="append", default=[], metavar="RUN=N",
                   help="demonstrations per task of a run trained on all of a build that is not on this machine "
                        "(RUN: the run directory's name; the count is the build manifest's train split)")
    p.add_argument("--records", action="append", default=[], metavar="RUN=EVAL_DIR",
                   help="also the validation rollouts of RUN's checkpoints in EVAL_DIR (an srwm-eval run directory)")
    args = p.parse_args(argv)
    given = {}
    for item in args.demos:
        name, _, n = item.partition("=")
        if not n.isdigit():
            p.error(f"--demos {item!r}: expected RUN=N")
        given[name] = int(n)
    rows = [r for run in args.runs for r in read_run(Path(run), given.get(Path(run).name))]
    for item in args.records:
        run, _, eval_dir = item.partition("=")
        if not eval_dir:
            p.error(f"--records {item!r}: expected RUN=EVAL_DIR")
        rows += read_records(Path(run), Path(eval_dir), given.get(Path(run).name))
    seen = set()
    for r in rows:
        if (r["run"], r["step"]) in seen:
            p.error(f"{r['run']} step {r['step']}: measured twice (in a selection and in --records)")
        seen.add((r["run"], r["step"]))
    rows.sort(key=lambda r: (r["run"], r["step"]))
    write(rows, Path(args.out))
    print(Path(args.out).with_suffix(".md").read_text())
    print(f"wrote {Path(args.out).with_suffix('.csv')}, .md, .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
