"""`srwm-eval`: closed-loop LIBERO evaluation of registered run configs.

    srwm-eval run RUN.toml [--out DIR] [--executor local|slurm|ray] [--tasks N] [--workers N] [--resume] [--video]
                  [--rules R1,R2] [--checkpoints NAME1,NAME2]
        every (checkpoint, task, test init, seed, rule) rollout of a run config -> records (`srwm-eval RUN.toml`
        too); shards of (checkpoint, task, init slice, rules) on datatrove's local, Slurm or Ray executor;
        --rules / --checkpoints run it in stages (the rest by a later --resume into the same directory)
    srwm-eval calibrate RUN.toml [--out DIR] [--workers N]
        fixed streams + selector on sampled validation placements -> the run's calibration file
    srwm-eval select RUN.toml [--out DIR] [--workers N] [--resume] [--checkpoints NAME1,NAME2]
        every eligible checkpoint of the registered training runs on sampled validation placements;
        the best success rate becomes each run's selection.json (eval.select)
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

COMMANDS = ("run", "calibrate", "select", "label")


def _names(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="srwm-eval", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, what in (("run", "evaluate a run config"), ("calibrate", "calibrate on sampled validation placements"),
                       ("select", "rank eligible checkpoints by closed-loop validation success")):
        sp = sub.add_parser(name, help=what)
        sp.add_argument("config", metavar="RUN.toml", help="run config (data_manifests/runs/*.toml)")
        sp.add_argument("--out", help="run directory (default outputs/eval/<run name>[-calibration|-select])")
        if name == "run":
            from srwm.cli.executor_args import add_executor_args

            add_executor_args(sp, "ranks (a rank runs a block of (checkpoint, task, init slice) shards)")
            sp.add_argument("--inits-per-shard", type=int, default=None,
                            help="starts in a shard's init slice (default: all of a task's)")
            sp.add_argument("--rules", type=_names, default=None, metavar="R1,R2",
                            help="a stage: only these registered rules now, the rest by a later --resume")
        else:
            sp.add_argument("--workers", type=int, default=1, help="parallel rollout processes")
        if name != "calibrate":
            sp.add_argument("--checkpoints", type=_names, default=None, metavar="NAME1,NAME2",
                            help="a stage: only these registered [[checkpoints]] names now" + (
                                "" if name == "run" else " (default --out gets their names)"))
            sp.add_argument("--resume", action="store_true", help="continue a run directory, skipping finished rollouts")
        if name == "run":
            sp.add_argument("--video", action="store_true", help="write an MP4 per rollout")
    sl = sub.add_parser("label", help="label every evaluated rollout of a run directory")
    sl.add_argument("run_dir", metavar="RUN_DIR")
    sl.add_argument("--plots", type=int, default=4, help="timeline PNGs to draw")
    sl.add_argument("--resume", action="store_true", help="continue from its ground_truth.json")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        argv.insert(0, "run")  # `srwm-eval RUN.toml`: the run command, as before subcommands
    args = _parser().parse_args(argv)
    from srwm.eval.protocol import RunConfigError, load_calibration, load_run_config
    from srwm.executors import ShardsIncomplete
    from srwm.records.outcomes import RecordError

    try:
        if args.command == "label":
            return _label(args)
        cfg = load_run_config(args.config)
        if args.command == "calibrate":
            from srwm.eval.parallel import calibrate

            out = Path(args.out or f"outputs/eval/{cfg.name}-calibration")
            cal = calibrate(cfg, out, args.workers)
            print(f"calibration -> {cal}")
            print(Path(cal).read_text())
            for name, g in load_calibration(cal).generators.items():
                # the repair rules' operating point: a low rate means most replans resample or fall back
                print(f"{name}: {100 * g.validation_acceptance:.0f}% of validation replans pass acceptance "
                      f"(score >= eta {g.eta:.4g}: {100 * (1 - cfg.validation.eta_quantile):.0f}% by construction; "
                      f"no predicted violation: {100 * g.validation_no_violation:.0f}%)")
            return 0
        if args.command == "select":
            from srwm.eval.select import select

            stage = "-" + "+".join(args.checkpoints) if args.checkpoints else ""
            out = Path(args.out or f"outputs/eval/{cfg.name}-select{stage}")
            for name, sel in select(cfg, out, args.workers, args.resume, args.checkpoints).items():
                rates = ", ".join(f"{s}: {100 * c['success']:.0f}%" for s, c in sel["candidates"].items())
                print(f"{name}: selected step {sel['step']} ({100 * sel['value']:.1f}% on {cfg.name}); {rates}")
            print(_success_table(out))
            return 0
        from srwm.cli.executor_args import describe_submission, spec_from_args
        from srwm.eval.parallel import evaluate

        out = Path(args.out or f"outputs/eval/{cfg.name}")
        summary = evaluate(cfg, out, args.workers, args.resume, args.video,
                           executor=spec_from_args(args, f"srwm-eval-{cfg.name}"), inits_per_shard=args.inits_per_shard,
                           rules=args.rules, checkpoints=args.checkpoints)
        if summary["submitted"]:
            print(f"{cfg.name}: {summary['jobs'] - summary['skipped']} rollouts in {summary['shards']} shards "
                  f"submitted ({describe_submission(summary)}); records land in {out}. Check, or rerun what "
                  f"failed, with: srwm-eval run {args.config} --out {out} --resume --executor slurm ...")
            return 0
        print(f"{cfg.name}: {summary['ran']} rollouts run in {summary['shards']} shards on {summary['tasks']} "
              f"rank(s), {summary['skipped']} already done, {summary['derived']} best-fixed rows, "
              f"{summary['rows']} records in {out} ({summary['wall_s']:.0f} s)")
        if args.rules or args.checkpoints:
            print(f"stage rules={','.join(args.rules or ('all',))} checkpoints={','.join(args.checkpoints or ('all',))}: "
                  f"{summary['jobs']} of {summary['registered']} registered rollouts; the rest with "
                  f"srwm-eval run {args.config} --out {out} --resume")
        print(_success_table(out))
        return 0
    except ShardsIncomplete as e:
        out = args.out or (f"outputs/eval/{cfg.name}" if args.command == "run" else "DIR")
        named = f" (failed shards named in {Path(out) / 'run_manifest.json'})" if args.command == "run" else ""
        print(f"srwm-eval: run incomplete{named}: {e}\nRerun the missing shards with: srwm-eval run {args.config} "
              f"--out {out} --resume", file=sys.stderr)
        return 3
    except (RunConfigError, RecordError, ValueError, FileNotFoundError) as e:
        print(f"srwm-eval: {e}", file=sys.stderr)
        return 1


def _success_table(out: Path) -> str:
    import dataclasses

    from srwm.records.outcomes import read_rollouts, ROLLOUTS_SUFFIX
    from srwm.eval.rules import oracle_at_k

    rows = read_rollouts(sorted((out / "rollouts").glob(f"*{ROLLOUTS_SUFFIX}")))
    shas: dict[str, set] = {}
    for r in rows:
        shas.setdefault(r.variant, set()).add(r.checkpoint_sha256)
    # a selection run holds several checkpoints of one variant: name each by its weights' hash
    rows = [dataclasses.replace(r, variant=f"{r.variant}@{r.checkpoint_sha256[:8]}") if len(shas[r.variant]) > 1 else r
            for r in rows]
    cells: dict[tuple, list[int]] = {}
    for r in rows:
        name = r.rule + (f":{r.candidate_id}" if r.rule in ("fixed", "best_fixed") else "")
        cells.setdefault((r.variant, name), []).append(int(r.success))
    lines = [f"{'generator':<20} {'rule':<18} {'success':>8} {'n':>4}"]
    for (v, name), s in sorted(cells.items()):
        lines.append(f"{v:<20} {name:<18} {100 * sum(s) / len(s):>7.1f}% {len(s):>4}")
    if rows and rows[0].K > 1:  # Oracle@1 is Candidate 0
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

    summary = label_run(Path(args.run_dir), plots=args.plots, resume=args.resume)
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
