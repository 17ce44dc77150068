"""`srwm-label`: the labeling side's command line.

    srwm-label parse FILE.bddl [--json]        BDDL -> TaskSpec
    srwm-label rollout FILE.bddl [...]         short scripted rollout, labels per frame
"""

from __future__ import annotations

import argparse
import sys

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
    spec = parse_bddl(args.file)
    if not args.no_joints:
        from srwm.labeling.fixtures import resolve_fixture_joints

        spec = resolve_fixture_joints(spec)
    print(spec.to_json(indent=2) if args.json else format_taskspec(spec))
    return 0


def _cmd_rollout(args) -> int:
    from srwm.labeling.rollout_demo import run_demo_rollout

    run_demo_rollout(args.file, init_index=args.init, steps=args.steps)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="srwm-label", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sp = sub.add_parser("parse", help="parse a LIBERO BDDL file into its TaskSpec")
    sp.add_argument("file")
    sp.add_argument("--json", action="store_true", help="print the TaskSpec as JSON")
    sp.add_argument("--no-joints", action="store_true",
                    help="skip resolving fixture joints from the asset XML (no LIBERO import)")
    sp.set_defaults(fn=_cmd_parse)
    sr = sub.add_parser("rollout", help="run a short scripted rollout and print per-frame labels")
    sr.add_argument("file")
    sr.add_argument("--init", type=int, default=0, help="official init-state index")
    sr.add_argument("--steps", type=int, default=60)
    sr.set_defaults(fn=_cmd_rollout)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except BDDLError as e:
        print(f"srwm-label: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
