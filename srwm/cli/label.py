"""`srwm-label`: the labeling side's command line.

    srwm-label parse FILE.bddl... [--json]     BDDL -> TaskSpec
    srwm-label rollout FILE.bddl [...]         scripted-expert rollout, labels per frame
    srwm-label build MANIFEST [--out DIR] [--executor local|slurm|ray] [--tasks N] [--workers N]
                              [--logging-dir DIR] [--resume]
                                               labeled LeRobot v3 dataset from a data manifest
    srwm-label inspect DATASET [--episode E --plot OUT.png]
                                               episodes, coverage, phases, negatives; label plot
"""

from __future__ import annotations

import argparse
import signal
import sys

from srwm.cli.executor_args import add_executor_args
from srwm.labeling.bddl import BDDLError, parse_bddl
from srwm.labeling.taskspec import TaskSpec


def format_taskspec(spec: TaskSpec) -> str:
    lines = [
        f"task      {spec.suite}/{spec.task_name}",
        f"language  {spec.language}",
        f"problem   {spec.problem_class}",
        f"sha256    {spec.bddl_sha256[:16]}",
        f"objects   {', '.join(f'{n}:{c}' for n, c in spec.objects.items())}",
        f"fixtures  {', '.join(f'{n}:{c}' for n, c in spec.fixtures.items())}",
        "regions",
    ]
    for r in spec.regions.values():
        lines.append(f"  {r.key:<48} {r.kind:<12} target={r.target}")
    lines.append(f"goal      {_format_node(spec, spec.goal)}")
    for lf in spec.goal_leaves:
        s = (f"  [{lf.index}] {lf.predicate}({', '.join(lf.args)}) desired={lf.desired} "
             f"target={lf.target} goal={lf.goal} kind={lf.kind} line={lf.line}")
        if lf.fixture is not None:
            s += f"\n      fixture {lf.fixture.kind} body={lf.fixture.body} joints={list(lf.fixture.joints)}"
        lines.append(s)
    return "\n".join(lines)


def _format_node(spec: TaskSpec, node) -> str:
    if node.op == "leaf":
        lf = spec.goal_leaves[node.leaf]
        s = f"{lf.predicate}({', '.join(lf.args)})"
        return s if lf.desired else f"not {s}"
    return f"{node.op}(" + ", ".join(_format_node(spec, c) for c in node.children) + ")"


def _cmd_parse(args) -> int:
    specs = []
    for f in args.files:
        spec = parse_bddl(f)
        if not args.no_joints:
            from srwm.labeling.fixtures import resolve_fixture_joints

            spec = resolve_fixture_joints(spec)
        specs.append(spec)
    if args.json:  # one file: its TaskSpec object; several: a list of them
        import json

        out = [s.to_dict() for s in specs]
        print(json.dumps(out[0] if len(out) == 1 else out, indent=2))
    else:
        print("\n\n".join(format_taskspec(s) for s in specs))
    return 0


def _cmd_rollout(args) -> int:
    from srwm.labeling.rollout_demo import run_demo_rollout

    run_demo_rollout(args.file, init_index=args.init, steps=args.steps, every=args.every)
    return 0


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _cmd_build(args) -> int:
    from pathlib import Path

    from srwm.cli.executor_args import describe_submission, spec_from_args
    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import build_dataset, staging_dir
    from srwm.executors import ShardsIncomplete

    m = load_manifest(args.manifest)
    policy = None
    if m.source == "policy_rollout":  # the closed loop is srwm.eval's: passed down to the source
        from srwm.eval.handover import policy_driver

        policy = policy_driver(m)
    out = Path(args.out) if args.out else Path("outputs") / "datasets" / m.name
    spec = spec_from_args(args, f"srwm-build-{m.name}")
    again = f"srwm-label build {args.manifest} --out {out} --resume"
    signal.signal(signal.SIGTERM, _interrupt)  # a killed build stops its workers and stays resumable
    try:
        res = build_dataset(m, out, resume=args.resume, executor=spec, policy=policy)
    except KeyboardInterrupt:
        print(f"srwm-label: interrupted; nothing at {out}. Finish with: {again} (partial work in "
              f"{staging_dir(out)})", file=sys.stderr)
        return 130
    except ShardsIncomplete as e:
        print(f"srwm-label: build incomplete, nothing merged at {out}: {e}\nRerun the missing shards with: {again}",
              file=sys.stderr)
        return 3
    if isinstance(res, dict):
        print(f"srwm-label: submitted {describe_submission(res)}; the merge stage writes {out}")
    else:
        print(f"srwm-label: wrote {out}")
    return 0


def _cmd_inspect(args) -> int:
    from srwm.datasets.inspect import plot_episode, summary

    print(summary(args.dataset))
    if args.plot:
        print(f"plot      {plot_episode(args.dataset, args.episode, args.plot)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="srwm-label", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sp = sub.add_parser("parse", help="parse LIBERO BDDL files into their TaskSpecs")
    sp.add_argument("files", nargs="+", metavar="FILE.bddl")
    sp.add_argument("--json", action="store_true", help="print the TaskSpec as JSON")
    sp.add_argument("--no-joints", action="store_true",
                    help="skip resolving fixture joints from the asset XML (no LIBERO import)")
    sp.set_defaults(fn=_cmd_parse)
    sr = sub.add_parser("rollout", help="run the scripted expert and print per-frame labels")
    sr.add_argument("file")
    sr.add_argument("--init", type=int, default=0, help="official init-state index")
    sr.add_argument("--steps", type=int, default=400, help="at most this many control steps")
    sr.add_argument("--every", type=int, default=1, help="print every N-th frame")
    sr.set_defaults(fn=_cmd_rollout)
    sb = sub.add_parser("build", help="build a labeled LeRobot v3 dataset from a data manifest")
    sb.add_argument("manifest")
    sb.add_argument("--out", default=None, help="dataset folder (default outputs/datasets/<name>)")
    sb.add_argument("--resume", action="store_true", help="reuse the episodes, shards and parts of an interrupted "
                                                          "build; run only the ranks that did not finish")
    add_executor_args(sb, "ranks (a rank builds a block of the manifest's tasks)")
    sb.set_defaults(fn=_cmd_build)
    si = sub.add_parser("inspect", help="summarise a built dataset; --plot draws one episode's labels")
    si.add_argument("dataset")
    si.add_argument("--episode", type=int, default=0)
    si.add_argument("--plot", default=None, help="PNG path for the episode's label timelines")
    si.set_defaults(fn=_cmd_inspect)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except BDDLError as e:
        print(f"srwm-label: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        from srwm.datasets.manifest import ManifestError
        from srwm.datasets.build_plan import BuildError
        from srwm.labeling.sources.hdf5 import DemoFormatError

        if isinstance(e, (ManifestError, BuildError, DemoFormatError)):
            print(f"srwm-label: error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
