"""A relation leaf (on / in): push a flat wide object to a table zone, go in sideways into a
region closed from above, else pick it up and place it."""

from __future__ import annotations

from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.sources.expert.skills import book, fixture, grasp, place, push, side_entry


def pick_place(ex, step):
    name = step.target
    if not ex.holding(name) and push.pushable(ex, name, step.goal):
        yield from push.push(ex, name, step.leaf)
        return
    if (lay := book.lay_in_plan(ex, step)) is not None:  # a book into a shelf layer lower than it
        yield from book.lay_in(ex, step, lay)
        return
    if step.leaf.predicate == "in" and (side := closed_above(ex, step.goal)) is not None:
        # in through the open side; where no way in is found, the top-down place below
        if (yield from side_entry.pick_place_side(ex, step, side)):
            return
    yield from fixture.shut_to_grasp(ex, step)
    ok = yield from grasp.pick(ex, name)
    if not ok:
        raise LeafFailed(f"could not grasp {name}")
    yield from place.place(ex, name, step.leaf)


def closed_above(ex, goal: str):
    """The way in (see `side_entry.entry_side`) when region `goal`'s own container covers
    it from above and is open on a side, else None: then the place goes in sideways."""
    return side_entry.entry_side(ex, goal)


