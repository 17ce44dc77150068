"""BDDL file -> TaskSpec (DESIGN §4).

A small s-expression reader that keeps line numbers, so every error names the file
and the line. Semantics follow LIBERO's own reader (`libero.envs.bddl_utils`): names
are lower-cased, region keys are `<target>_<region>`, the goal is a conjunction of
native predicates. Nothing is inferred from the task name.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

from srwm.labeling.taskspec import (
    FIXTURE_GOAL_STATE,
    FIXTURE_KINDS,
    FIXTURE_PREDICATES,
    RELATION_PREDICATES,
    SUPPORTED_PREDICATES,
    UNARY_PREDICATES,
    WORKSPACE_CATEGORIES,
    FixtureRef,
    GoalLeaf,
    GoalNode,
    Region,
    TaskSpec,
)


class BDDLError(ValueError):
    """The file is not a well-formed LIBERO BDDL problem."""

    def __init__(self, path: str, line: int | None, message: str):
        self.path, self.line = path, line
        where = f"{path}:{line}" if line else path
        super().__init__(f"{where}: {message}")


class UnsupportedPredicate(BDDLError):
    """A goal uses a predicate LIBERO's native evaluator does not implement."""

    def __init__(self, path: str, line: int, predicate: str):
        self.predicate = predicate
        super().__init__(
            path, line,
            f"unsupported predicate {predicate!r} in :goal "
            f"(supported: {', '.join(SUPPORTED_PREDICATES)})",
        )


@dataclass
class Sexp:
    """A parenthesised list with the line of its opening bracket."""

    items: list
    line: int

    def head(self) -> str | None:
        return self.items[0].text if self.items and isinstance(self.items[0], Atom) else None


@dataclass
class Atom:
    text: str
    line: int


_TOKEN = re.compile(r"[()]|[^\s()]+")


def read_sexp(text: str, path: str) -> Sexp:
    """Tokenise `text` (comments after ';' removed, lower-cased) into one top-level Sexp."""
    stack: list[Sexp] = []
    top: Sexp | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        for tok in _TOKEN.findall(raw.split(";", 1)[0].lower()):
            if tok == "(":
                node = Sexp([], lineno)
                if stack:
                    stack[-1].items.append(node)
                elif top is not None:
                    raise BDDLError(path, lineno, "content after the end of the (define ...) form")
                else:
                    top = node
                stack.append(node)
            elif tok == ")":
                if not stack:
                    raise BDDLError(path, lineno, "unbalanced ')': no matching '('")
                stack.pop()
            else:
                if not stack:
                    raise BDDLError(path, lineno, f"text {tok!r} outside any (...) form: not a BDDL file")
                stack[-1].items.append(Atom(tok, lineno))
    if stack:
        raise BDDLError(
            path, stack[-1].line,
            f"file ends inside a '(' opened here ({len(stack)} unclosed): truncated file?",
        )
    if top is None:
        raise BDDLError(path, None, "no (define ...) form found: not a BDDL file")
    return top


def _atoms(sexp: Sexp, path: str, what: str) -> list[str]:
    out = []
    for it in sexp.items[1:]:
        if not isinstance(it, Atom):
            raise BDDLError(path, it.line, f"{what}: expected names, found a nested list")
        out.append(it.text)
    return out


def _typed_list(sexp: Sexp, path: str, what: str) -> dict[str, str]:
    """`a b - type c - type2` -> {a: type, b: type, c: type2}."""
    names = _atoms(sexp, path, what)
    out: dict[str, str] = {}
    pending: list[str] = []
    i = 0
    while i < len(names):
        if names[i] == "-":
            if i + 1 >= len(names):
                raise BDDLError(path, sexp.line, f"{what}: '-' without a type")
            for n in pending:
                out[n] = names[i + 1]
            pending = []
            i += 2
        else:
            pending.append(names[i])
            i += 1
    if pending:
        raise BDDLError(path, sexp.line, f"{what}: names without a type: {pending}")
    return out


def _parse_region(r: Sexp, path: str) -> tuple[str, str, list]:
    if not r.items or not isinstance(r.items[0], Atom):
        raise BDDLError(path, r.line, "region without a name")
    name = r.items[0].text
    target, ranges = None, []
    for attr in r.items[1:]:
        if not isinstance(attr, Sexp) or attr.head() is None:
            raise BDDLError(path, getattr(attr, "line", r.line), f"region {name!r}: malformed attribute")
        key = attr.head()
        if key == ":target":
            vals = _atoms(attr, path, f"region {name!r} :target")
            if len(vals) != 1:
                raise BDDLError(path, attr.line, f"region {name!r}: :target needs one name")
            target = vals[0]
        elif key == ":ranges":
            if len(attr.items) != 2 or not isinstance(attr.items[1], Sexp):
                raise BDDLError(path, attr.line, f"region {name!r}: :ranges must hold one list of ranges")
            for rect in attr.items[1].items:
                vals = [a.text for a in rect.items if isinstance(a, Atom)] if isinstance(rect, Sexp) else []
                try:
                    nums = tuple(float(v) for v in vals)
                except ValueError:
                    raise BDDLError(path, rect.line, f"region {name!r}: non-numeric range {vals}") from None
                if len(nums) != 4:
                    raise BDDLError(path, rect.line, f"region {name!r}: a range needs 4 numbers, got {len(nums)}")
                ranges.append(nums)
        elif key in (":yaw_rotation", ":rgba"):
            pass  # placement/visual only; the labels do not use them
        else:
            raise BDDLError(path, attr.line, f"region {name!r}: unknown attribute {key!r}")
    if target is None:
        raise BDDLError(path, r.line, f"region {name!r} has no :target")
    return name, target, ranges


def _goal_tree(node, path: str, leaves: list[GoalLeaf], spec_ctx: dict, desired: bool = True) -> GoalNode:
    if not isinstance(node, Sexp) or node.head() is None:
        raise BDDLError(path, node.line, "malformed goal expression")
    head = node.head()
    if head in ("and", "or"):
        kids = tuple(_goal_tree(c, path, leaves, spec_ctx, desired) for c in node.items[1:])
        if not kids:
            raise BDDLError(path, node.line, f"empty ({head}) in :goal")
        return GoalNode(head, kids)
    if head == "not":
        if len(node.items) != 2:
            raise BDDLError(path, node.line, "(not ...) takes exactly one expression")
        child = node.items[1]
        if isinstance(child, Sexp) and child.head() in SUPPORTED_PREDICATES:
            # A negated leaf: keep it one leaf with desired=False, so labels stay per leaf.
            return _goal_tree(child, path, leaves, spec_ctx, not desired)
        return GoalNode("not", (_goal_tree(child, path, leaves, spec_ctx, desired),))
    args = tuple(_atoms(node, path, f"({head} ...)"))
    if head not in SUPPORTED_PREDICATES:
        if spec_ctx["strict"]:
            raise UnsupportedPredicate(path, node.line, head)
        target = args[0] if args else ""
        leaves.append(GoalLeaf(len(leaves), head, args, desired, target=target,
                               goal=args[1] if len(args) > 1 else head, kind="unsupported",
                               line=node.line, supported=False))
        return GoalNode("leaf", leaf=len(leaves) - 1)
    leaves.append(_make_leaf(len(leaves), head, args, desired, node.line, path, spec_ctx))
    return GoalNode("leaf", leaf=len(leaves) - 1)


def _make_leaf(index, pred, args, desired, line, path, ctx) -> GoalLeaf:
    known, regions = ctx["known"], ctx["regions"]
    for a in args:
        if a not in known:
            raise BDDLError(path, line, f"({pred} ...) names {a!r}, which is not an object, fixture or region")
        if a in regions and regions[a].kind == "unbound":
            raise BDDLError(path, line, f"({pred} ...) names region {a!r}, whose :target is not declared")
    if pred in RELATION_PREDICATES:
        if len(args) != 2:
            raise BDDLError(path, line, f"({pred} ...) takes 2 arguments, got {len(args)}")
        return GoalLeaf(index, pred, args, desired, target=args[0], goal=args[1], kind="relation", line=line)
    if pred in UNARY_PREDICATES:
        if len(args) != 1:
            raise BDDLError(path, line, f"({pred} ...) takes 1 argument, got {len(args)}")
        return GoalLeaf(index, pred, args, desired, target=args[0], goal=pred, kind="unary", line=line)
    assert pred in FIXTURE_PREDICATES
    if len(args) != 1:
        raise BDDLError(path, line, f"({pred} ...) takes 1 argument, got {len(args)}")
    entity = args[0]
    body = ctx["regions"][entity].target if entity in ctx["regions"] else entity
    category = ctx["fixtures"].get(body) or ctx["objects"].get(body)
    kind = FIXTURE_KINDS.get(category, "articulated")
    ref = FixtureRef(entity=entity, body=body, category=category, kind=kind)
    goal_state = FIXTURE_GOAL_STATE[pred]
    return GoalLeaf(index, pred, args, desired, target=entity, goal=goal_state, kind="fixture", line=line, fixture=ref)


def parse_bddl(path: str | Path, text: str | None = None, strict: bool = True) -> TaskSpec:
    """Parse one LIBERO BDDL problem file into its TaskSpec.

    Raises BDDLError (or its subclass UnsupportedPredicate) naming file and line.
    With strict=False an unsupported goal predicate is kept as a leaf with
    `supported=False`: the labeler masks it (mask 0), never labels it negative.
    """
    path = str(path)
    if text is None:
        try:
            raw = Path(path).read_bytes()
        except OSError as e:
            raise BDDLError(path, None, f"cannot read: {e.strerror}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise BDDLError(path, None, "not a text file (not UTF-8): not a BDDL file") from None
    else:
        raw = text.encode()
    top = read_sexp(text, path)
    if top.head() != "define":
        raise BDDLError(path, top.line, f"expected (define (problem ...) ...), found ({top.head()} ...)")

    sections: dict[str, Sexp] = {}
    problem_class = None
    for grp in top.items[1:]:
        if not isinstance(grp, Sexp) or grp.head() is None:
            raise BDDLError(path, getattr(grp, "line", top.line), "malformed section in (define ...)")
        h = grp.head()
        if h == "problem":
            problem_class = grp.items[1].text if len(grp.items) > 1 else None
        elif h in sections:
            raise BDDLError(path, grp.line, f"section {h} appears twice")
        else:
            sections[h] = grp
    for required in (":objects", ":goal"):
        if required not in sections:
            raise BDDLError(path, None, f"missing {required} section (truncated or not a LIBERO problem?)")

    language = " ".join(a.text for a in sections[":language"].items[1:] if isinstance(a, Atom)) \
        if ":language" in sections else ""
    objects = _typed_list(sections[":objects"], path, ":objects")
    fixtures = _typed_list(sections[":fixtures"], path, ":fixtures") if ":fixtures" in sections else {}

    regions: dict[str, Region] = {}
    if ":regions" in sections:
        for r in sections[":regions"].items[1:]:
            if not isinstance(r, Sexp):
                raise BDDLError(path, r.line, "expected a (region ...) entry in :regions")
            name, target, ranges = _parse_region(r, path)
            if target in fixtures and fixtures[target] in WORKSPACE_CATEGORIES:
                kind = "table_zone"
            elif target in objects:
                kind = "object_site"
            elif target in fixtures:
                kind = "fixture_site"
            else:
                # Official files keep regions of removed objects; LIBERO ignores them, so do we,
                # unless a goal leaf names one (checked in _make_leaf).
                kind = "unbound"
            key = f"{target}_{name}"
            regions[key] = Region(key=key, name=name, target=target, kind=kind, ranges=tuple(ranges))

    obj_of_interest = tuple(_atoms(sections[":obj_of_interest"], path, ":obj_of_interest")) \
        if ":obj_of_interest" in sections else ()
    init = []
    if ":init" in sections:
        for p in sections[":init"].items[1:]:
            if not isinstance(p, Sexp):
                raise BDDLError(path, p.line, "expected (predicate ...) entries in :init")
            init.append(tuple(a.text for a in p.items if isinstance(a, Atom)))

    goal_sec = sections[":goal"]
    if len(goal_sec.items) != 2:
        raise BDDLError(path, goal_sec.line, ":goal must hold exactly one expression")
    ctx = {"known": set(objects) | set(fixtures) | set(regions), "regions": regions,
           "objects": objects, "fixtures": fixtures, "strict": strict}
    leaves: list[GoalLeaf] = []
    goal = _goal_tree(goal_sec.items[1], path, leaves, ctx)
    if goal.op == "leaf":  # LIBERO treats a bare predicate as a one-leaf conjunction
        goal = GoalNode("and", (goal,))

    p = Path(path)
    return TaskSpec(
        language=language,
        problem_class=problem_class or "unknown",
        suite=p.parent.name,
        task_name=p.stem,
        bddl_path=path,
        bddl_sha256=hashlib.sha256(raw).hexdigest(),
        objects=objects,
        fixtures=fixtures,
        regions=regions,
        obj_of_interest=obj_of_interest,
        init=tuple(init),
        goal_leaves=tuple(leaves),
        goal=goal,
    )
