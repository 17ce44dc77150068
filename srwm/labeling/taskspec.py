"""TaskSpec: the canonical predicate graph of a LIBERO task (DESIGN §4).

Plain, JSON-serialisable dataclasses. Built by `labeling.bddl.parse_bddl` from the
BDDL file alone; nothing here touches a simulator.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

# Predicates LIBERO's native evaluator implements (libero.envs.predicates), lower case.
RELATION_PREDICATES = ("on", "in")
FIXTURE_PREDICATES = ("open", "close", "turnon", "turnoff")
UNARY_PREDICATES = ("up",)
SUPPORTED_PREDICATES = RELATION_PREDICATES + FIXTURE_PREDICATES + UNARY_PREDICATES

# The desired fixture state each fixture predicate asks for: the "goal" role of its leaf.
FIXTURE_GOAL_STATE = {"open": "open", "close": "closed", "turnon": "on", "turnoff": "off"}

# Fixture categories that are the arena itself: their regions are table/floor zones.
WORKSPACE_CATEGORIES = frozenset(
    {"kitchen_table", "living_room_table", "study_table", "coffee_table", "table", "floor"}
)

# Articulated fixture categories -> the kind of state their joint encodes.
FIXTURE_KINDS = {
    "wooden_cabinet": "drawer",
    "white_cabinet": "drawer",
    "yellow_cabinet": "drawer",
    "short_cabinet": "drawer",
    "microwave": "microwave",
    "short_fridge": "door",
    "flat_stove": "stove",
    "yellow_stove": "stove",
}


@dataclass(frozen=True)
class Region:
    """A BDDL region. `key` is LIBERO's full key `<target>_<name>`."""

    key: str
    name: str
    target: str
    kind: str  # "table_zone" | "object_site" | "fixture_site" | "unbound" (target not declared)
    ranges: tuple[tuple[float, float, float, float], ...] = ()


@dataclass(frozen=True)
class FixtureRef:
    """Which articulated part a fixture leaf reads.

    `entity` is the leaf argument (a fixture name or one of its site keys), `body` the
    fixture object it belongs to, `kind` one of FIXTURE_KINDS' values. `joints` are the
    MuJoCo joint names LIBERO's predicate iterates over, resolved from the fixture's
    asset XML by `labeling.fixtures.resolve_fixture_joints` (empty until resolved).
    """

    entity: str
    body: str
    category: str
    kind: str
    joints: tuple[str, ...] = ()


@dataclass(frozen=True)
class GoalLeaf:
    """One goal predicate with its role bindings.

    target: the object moved, or the fixture part acted on.
    goal:   the receptacle / surface / region, or the desired fixture state.
    """

    index: int
    predicate: str
    args: tuple[str, ...]
    desired: bool
    target: str
    goal: str
    kind: str  # "relation" | "fixture" | "unary"
    line: int
    fixture: FixtureRef | None = None
    supported: bool = True  # False: kept by parse_bddl(strict=False); its labels are masked


@dataclass(frozen=True)
class GoalNode:
    """Conjunction structure: op in {"and", "or", "not", "leaf"}; leaves point into goal_leaves."""

    op: str
    children: tuple["GoalNode", ...] = ()
    leaf: int | None = None

    def evaluate(self, truth: list[bool]) -> bool:
        if self.op == "leaf":
            return bool(truth[self.leaf])
        vals = [c.evaluate(truth) for c in self.children]
        if self.op == "and":
            return all(vals)
        if self.op == "or":
            return any(vals)
        if self.op == "not":
            return not vals[0]
        raise ValueError(f"unknown goal op {self.op!r}")


@dataclass(frozen=True)
class TaskSpec:
    language: str
    problem_class: str
    suite: str
    task_name: str
    bddl_path: str
    bddl_sha256: str
    objects: dict[str, str]  # name -> category
    fixtures: dict[str, str]
    regions: dict[str, Region]
    obj_of_interest: tuple[str, ...]
    init: tuple[tuple[str, ...], ...]
    goal_leaves: tuple[GoalLeaf, ...]
    goal: GoalNode
    fixture_joints_resolved: bool = False

    @property
    def n_leaves(self) -> int:
        return len(self.goal_leaves)

    def entity_names(self) -> list[str]:
        """Objects then fixtures, in file order: the id space of role-binding targets."""
        return list(self.objects) + list(self.fixtures)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), **kw)

    @staticmethod
    def from_dict(d: dict) -> "TaskSpec":
        def node(n: dict) -> GoalNode:
            return GoalNode(n["op"], tuple(node(c) for c in n["children"]), n["leaf"])

        leaves = tuple(
            GoalLeaf(
                **{**lf, "args": tuple(lf["args"]),
                   "fixture": None if lf["fixture"] is None
                   else FixtureRef(**{**lf["fixture"], "joints": tuple(lf["fixture"]["joints"])})}
            )
            for lf in d["goal_leaves"]
        )
        regions = {
            k: Region(**{**r, "ranges": tuple(tuple(x) for x in r["ranges"])})
            for k, r in d["regions"].items()
        }
        return TaskSpec(
            **{
                **d,
                "regions": regions,
                "obj_of_interest": tuple(d["obj_of_interest"]),
                "init": tuple(tuple(x) for x in d["init"]),
                "goal_leaves": leaves,
                "goal": node(d["goal"]),
            }
        )

    @staticmethod
    def from_json(s: str) -> "TaskSpec":
        return TaskSpec.from_dict(json.loads(s))


def replace(spec: TaskSpec, **changes) -> TaskSpec:
    return dataclasses.replace(spec, **changes)


__all__ = [
    "Region", "FixtureRef", "GoalLeaf", "GoalNode", "TaskSpec", "replace",
    "SUPPORTED_PREDICATES", "RELATION_PREDICATES", "FIXTURE_PREDICATES",
    "UNARY_PREDICATES", "FIXTURE_GOAL_STATE", "WORKSPACE_CATEGORIES", "FIXTURE_KINDS",
]
