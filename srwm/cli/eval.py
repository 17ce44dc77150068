"""`srwm-eval`: closed-loop LIBERO evaluation of registered run configs.

    srwm-eval RUN.toml [--out DIR] [--workers N] [--resume] [--video]
        every (checkpoint, task, test init, seed, rule) rollout of a run config -> records
    srwm-eval calibrate RUN.toml [--out DIR] [--workers N]
        fixed streams + selector on sampled validation placements -> the run's calibration file
    srwm-eval label RUN_DIR [--plots N] [--resume]
        label every evaluated rollout from its stored states; violation precision / recall; graded outcome
        (contact, grasp, furthest phase, eef-target distance) per checkpoint / rule; timelines
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="srwm-eval", description=__doc__.split("\n")[0])
    p.add_argument("config", help="run config (data_manifests/runs/*.toml), or 'calibrate' / 'label'")
    p.add_argument("target", nargs="?", help="RUN.toml after 'calibrate', RUN_DIR after 'label'")
    p.add_argument("--out", help="run directory (default outputs/eval/<run name>)")
    p.add_argument("--workers", type=int, default=1, help="parallel rollout processes")
    p.add_argument("--resume", action="store_true",
                   help="continue a run directory (label: its ground_truth.json), skipping finished rollouts")
    p.add_argument("--video", action="store_true", help="write an MP4 per rollout")
    p.add_argument("--plots", type=int, default=4, help="label: timeline PNGs to draw")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from srwm.eval.protocol import RunConfigError, load_run_config
    from srwm.eval.records import RecordError

    try:
        if args.config == "label":
            return _label(args)
        calib = args.config == "calibrate"
        path = args.target if calib else args.config
        if path is None:
            print("srwm-eval calibrate: needs RUN.toml", file=sys.stderr)
            return 2
        cfg = load_run_config(path)
        if calib:
            from srwm.eval.parallel import calibrate

            out = Path(args.out or f"outputs/eval/{cfg.name}-calibration")
            cal = calibrate(cfg, out, args.workers)
            print(f"calibration -> {cal}")
            print(Path(cal).read_text())
            return 0
        from srwm.eval.parallel import evaluate

        out = Path(args.out or f"outputs/eval/{cfg.name}")
        summary = evaluate(cfg, out, args.workers, args.resume, args.video)
        print(f"{cfg.name}: {summary['ran']} rollouts run, {summary['skipped']} already done, "
              f"{summary['derived']} best-fixed rows, {summary['rows']} records in {out} "
              f"({summary['wall_s']:.0f} s)")
        print(_success_table(out))
        return 0
    except (RunConfigError, RecordError, ValueError, FileNotFoundError) as e:
        print(f"srwm-eval: {e}", file=sys.stderr)
        return 1


def _success_table(out: Path) -> str:
    from srwm.eval.records import read_rollouts, ROLLOUTS_SUFFIX
    from srwm.eval.rules import oracle_at_k

    rows = read_rollouts(sorted((out / "rollouts").glob(f"*{ROLLOUTS_SUFFIX}")))
    cells: dict[tuple, list[int]] = {}
    for r in rows:
        name = r.rule + (f":{r.candidate_id}" if r.rule in ("fixed", "best_fixed") else "")
        cells.setdefault((r.variant, name), []).append(int(r.success))
    lines = [f"{'generator':<20} {'rule':<18} {'success':>8} {'n':>4}"]
    for (v, name), s in sorted(cells.items()):
        lines.append(f"{v:<20} {name:<18} {100 * sum(s) / len(s):>7.1f}% {len(s):>4}")
    if rows:
        K = rows[0].K
        try:
            orc = oracle_at_k(rows, K)
            by_v: dict[str, list[int]] = {}
            for (v, *_), y in orc.items():
                by_v.setdefault(v, []).append(y)
            for v, s in sorted(by_v.items()):
                lines.append(f"{v:<20} {f'Oracle@{K} (diag.)':<18} {100 * sum(s) / len(s):>7.1f}% {len(s):>4}")
        except ValueError as e:
            lines.append(f"(no Oracle@{K}: {e})")
    return "\n".join(lines)


def _label(args) -> int:
    from srwm.eval.labels_after import label_run

    if not args.target:
        print("srwm-eval label: needs RUN_DIR", file=sys.stderr)
        return 2
    summary = label_run(Path(args.target), plots=args.plots, resume=args.resume)
    graded = summary.pop("graded")
    for k, v in summary.items():
        print(f"{k:<28} {v}")
    print(f"\n{'checkpoint / rule':<34} {'n':>4} {'success':>8} {'contact':>8} {'grasp':>6} {'leaf':>5} "
          f"{'eef-target cm':>14} {'lift cm':>8}  furthest phase   (cm: medians over rollouts)")
    for name, g in graded.items():
        phases = ", ".join(f"{p} {c}" for p, c in sorted(g["furthest_phase"].items()))
        cm = lambda x: "n/a" if x is None else f"{x:.1f}"  # noqa: E731
        print(f"{name:<34} {g['n']:>4} {g['success']:>8} {g['contact']:>8} {g['grasp']:>6} {g['established']:>5} "
              f"{cm(g['min_eef_target_cm']):>14} {cm(g['max_lift_cm']):>8}  {phases}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
