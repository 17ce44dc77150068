"""The expert's plan: the goal leaves of a TaskSpec turned into ordered skill steps.

    relation on/in   -> pick_place(target -> receptacle)
    open / close     -> open / close (fixture)
    turnon / turnoff -> turnon / turnoff (fixture)

Ordering (`plan_order`): by the leaves' dependencies (`dependencies`: a container opened
before something goes in, an object released before its container is shut, a stack built
bottom up), ties broken by opening leaves first, relation leaves next, closing leaves last;
an `in` leaf whose container is a fixture site gets an implicit "open it" step before it
(bound to the real articulated part, or dropped, by `Expert.resolve_implicit`). The
Expert re-checks earlier leaves after each step and redoes one a later step undid.
Pure TaskSpec logic: no simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.taskspec import GoalLeaf, TaskSpec

FIXTURE_SKILLS = {"open": "open", "close": "close", "turnon": "turnon", "turnoff": "turnoff"}


@dataclass
class Step:
    """One planned skill: kind in {pick_place, open, close, turnon, turnoff}."""

    kind: str
    leaf: GoalLeaf | None
    target: str  # object / fixture site
    goal: str  # receptacle / desired state
    implicit: bool = False  # a precondition the goal does not name

    def describe(self) -> str:
        return f"{self.kind}({self.target} -> {self.goal}){' [implicit]' if self.implicit else ''}"


RANK = {"open": 1, "turnon": 1, "pick_place": 2, "close": 3, "turnoff": 3}  # ties: opening first, shutting last


def _owner(spec: TaskSpec, name: str) -> str:
    """The fixture / object a region belongs to (a name that is no region is its own)."""
    region = spec.regions.get(name)
    return region.target if region is not None else name


def _same_part(spec: TaskSpec, fixture: str, region: str) -> bool:
    """A fixture leaf's entity gates `region`: the region itself (a drawer's site) or the
    fixture it belongs to (the microwave and its heating region)."""
    return fixture == region or (fixture not in spec.regions and _owner(spec, region) == fixture)


def steps_of(spec: TaskSpec) -> list[Step]:
    """One step per goal leaf, in BDDL order; LeafFailed on a leaf the expert has no skill for."""
    out = []
    for lf in spec.goal_leaves:
        if not lf.desired:
            raise LeafFailed(f"unsupported negated leaf (not ({lf.predicate} {' '.join(lf.args)}))")
        if lf.kind == "relation" and lf.predicate in ("on", "in"):
            out.append(Step("pick_place", lf, lf.target, lf.goal))
        elif lf.kind == "fixture" and lf.predicate in FIXTURE_SKILLS:
            out.append(Step(FIXTURE_SKILLS[lf.predicate], lf, lf.target, lf.goal))
        else:
            raise LeafFailed(f"unsupported leaf {lf.predicate}({', '.join(lf.args)}) of kind {lf.kind!r}: "
                             f"the expert has no skill for it")
    return out


def dependencies(spec: TaskSpec, steps: list[Step]) -> dict[int, set[int]]:
    """{i: indices of the steps that must come before step i}:

    - a container opened before something is put in it (an explicit open of its part);
    - an object released in a container before the container is shut on it;
    - bottom up: an object moved before something is put on / in it (the bowl goes into the
      tray before the other bowl is stacked on it, so the hand never carries a stack);
    - one part of a fixture shut before another is opened (an open drawer hangs over the
      front of the one below, where the hand pushes it shut)."""
    before: dict[int, set[int]] = {i: set() for i in range(len(steps))}
    for i, a in enumerate(steps):
        for j, b in enumerate(steps):
            if i == j:
                continue
            if a.kind == "pick_place" and b.kind == "open" and a.leaf.predicate == "in" and _same_part(spec, b.target, a.goal):
                before[i].add(j)
            if a.kind == "close" and b.kind == "pick_place" and b.leaf.predicate == "in" and _same_part(spec, a.target, b.goal):
                before[i].add(j)
            if a.kind == "pick_place" and b.kind == "pick_place" and _owner(spec, a.goal) == b.target:
                before[i].add(j)
            if (a.kind == "open" and b.kind == "close" and a.target != b.target and a.target in spec.regions
                    and _owner(spec, a.target) == _owner(spec, b.target)):
                before[i].add(j)
    return before


def order_steps(spec: TaskSpec, steps: list[Step]) -> list[Step]:
    """A topological order of `dependencies`, ties (and any cycle) broken by RANK and then
    BDDL order."""
    before = dependencies(spec, steps)
    key = lambda i: (RANK.get(steps[i].kind, 2), i)  # noqa: E731
    done: list[int] = []
    left = set(range(len(steps)))
    while left:
        ready = [i for i in left if before[i] <= set(done)] or list(left)  # a cycle: rank order
        nxt = min(ready, key=key)
        done.append(nxt)
        left.remove(nxt)
    return [steps[i] for i in done]


def plan_order(spec: TaskSpec, ordered: bool = True) -> list[Step]:
    """The goal leaves as skill steps (see module docstring): ordered by their dependencies
    (`ordered=False`: in BDDL order), each `in` leaf into a fixture site preceded by an
    implicit open of it unless an explicit open of it comes earlier."""
    steps = steps_of(spec)
    if ordered:
        steps = order_steps(spec, steps)
    out: list[Step] = []
    for st in steps:
        if st.kind == "pick_place" and st.leaf.predicate == "in":
            region = spec.regions.get(st.goal)
            opened = any(s.kind == "open" and s.target == st.goal for s in out)
            if region is not None and region.kind == "fixture_site" and not opened:
                out.append(Step("open", None, st.goal, "open", implicit=True))
        out.append(st)
    return out
