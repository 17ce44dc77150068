"""What the expert does first when it takes over with an object in the hand (an expert constructed on a
state someone else reached: a policy's hand-over, an injected deviation): let go in place where the object's
leaf already holds, else put it down on the table clear of everything else (`set_down`). Carrying it on to
its own goal is the planner's choice (`Expert._take_over_hand`), not this module's."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources.expert.config import OPEN
from srwm.labeling.sources.expert.skills.place import put_down


def held_object(ex) -> str | None:
    """The task object both finger pads hold, if any."""
    for name in ex.spec.objects:
        if name in ex.inner.obj_body_id and ex.holding(name):
            return name
    return None


def release_in_place(ex):
    """Open the hand where it is and lift clear (the object already lies where its leaf wants it)."""
    yield from ex.hold(ex.cfg.release_steps, OPEN)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.08], None, OPEN, tol=0.015, max_steps=40)


def table_spot(ex, name: str, rings=(0.0, 0.06, 0.09, 0.12, 0.15, 0.18, 0.21, 0.24), n: int = 12):
    """(body-origin xy, floor z) of the nearest spot to where the held object is whose footprint (plus 2 cm)
    has nothing but the table under it and no other object or fixture within it; None when none is found."""
    sh = ex.shape(name)
    here = ex.obj_pos(name)[:2]
    off = sh.center - here  # footprint centre relative to the body origin
    r = 0.5 * max(sh.length, sh.width) + 0.02
    tables = [n_ for n_ in ex.inner.fixtures_dict if "table" in n_]
    if not tables:
        return None
    table_z = float(ex.cloud(ex.body_id(tables[0]))[:, 2].max())
    others = ex.obstacle_points(exclude=(name,))
    others = others[others[:, 2] > table_z + 0.003][:, :2] if len(others) else np.zeros((0, 2))
    ring = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    for rad in rings:
        for a in np.linspace(0, 2 * np.pi, n if rad else 1, endpoint=False):
            xy = here + rad * np.array([np.cos(a), np.sin(a)])
            c = xy + off
            if len(others) and np.linalg.norm(others - c, axis=1).min() < r:
                continue
            z = ex.surface_z([c] + list(c + 0.8 * r * ring), table_z + 0.3, skip=(name,))
            if z is None or abs(z - table_z) > 0.005:  # off the table, or something under it
                continue
            return xy, table_z
    return None


def set_down(ex, name: str):
    """Put the held object down on the table (`table_spot`), release and retreat; where no free spot is
    found, lower it where it is onto whatever is below it. Returns whether it is out of the hand."""
    spot = table_spot(ex, name)
    if spot is None:
        xy = ex.obj_pos(name)[:2]
        z = ex.surface_z([ex.shape(name).center], ex.eef_pos()[2], skip=(name,))
        floor = z if z is not None else float(ex.cloud(ex.body_id(name))[:, 2].min()) - 0.02
        ex.log.append(f"set down {name}: no free table spot, lowered in place")
    else:
        xy, floor = spot
        ex.log.append(f"set down {name} at ({xy[0]:.3f}, {xy[1]:.3f}) before the plan")
    yield from put_down(ex, name, xy, floor)
    return not ex.holding(name)
