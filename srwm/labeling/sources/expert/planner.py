"""The expert's plan: the goal leaves of a TaskSpec turned into ordered skill steps.

    relation on/in   -> pick_place(target -> receptacle)
    open / close     -> open / close (fixture)
    turnon / turnoff -> turnon / turnoff (fixture)

Ordering (`plan_order`): opening leaves first, relation leaves next, closing leaves
last; an `in` leaf whose container is a fixture site gets an implicit "open it" step
first (bound to the real articulated part, or dropped, by `Expert.resolve_implicit`).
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


def plan_order(spec: TaskSpec) -> list[Step]:
    """Order the goal leaves into skills (see module docstring)."""
    opening, relations, closing = [], [], []
    fixture_of_region = {}
    for lf in spec.goal_leaves:
        if lf.kind == "fixture":
            fixture_of_region[lf.target] = lf
    for lf in spec.goal_leaves:
        if lf.kind == "relation":
            relations.append(Step("pick_place", lf, lf.target, lf.goal))
        elif lf.kind == "fixture":
            kind = FIXTURE_SKILLS[lf.predicate]
            (closing if kind in ("close", "turnoff") else opening).append(Step(kind, lf, lf.target, lf.goal))
        else:
            raise LeafFailed(f"unsupported leaf kind {lf.kind!r} ({lf.predicate})")
    pre = []
    for st in relations:
        if st.leaf.predicate == "in":
            region = spec.regions.get(st.goal)
            if region is not None and region.kind == "fixture_site":
                pre.append(Step("open", None, st.goal, "open", implicit=True))
    # an explicit open of the same region already covers the implicit one
    explicit = {s.target for s in opening if s.kind == "open"}
    pre = [p for p in pre if p.target not in explicit]
    return pre + opening + relations + closing
