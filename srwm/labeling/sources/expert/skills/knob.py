"""Knobs (a stove's burner switch): turned on or off by pushing the knob's lever sideways
about its hinge (`hinge.sweep` on the lever alone)."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.skills import hinge


def lever_points(ex, jname: str) -> np.ndarray:
    """The knob's lever: the raised part of the knob on the side where it reaches farthest
    from the axis. A dial's raised parts sit on both sides of the axis (a lever and its
    counterweight); pushed as one, their tangents cancel and the push has no direction."""
    pts = ex.part_cloud(jname)
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    rel = pts - anchor
    h = rel @ axis
    radial = rel - h[:, None] * axis
    rad = np.linalg.norm(radial, axis=1)
    raised = h > h.min() + ex.cfg.knob_raised * (h.max() - h.min())
    if raised.sum() < 3:
        return pts
    k = np.flatnonzero(raised)[np.argmax(rad[raised])]
    d = radial[k] / max(rad[k], 1e-9)
    lever = raised & (radial @ d > 0.5 * rad) & (rad > 0.01)
    return pts[lever] if lever.sum() >= 3 else pts


def turn(ex, st, jname, qg, sgn):
    """Push the knob's trailing face round; where that stalls (the faces the push meets lie on
    both sides of the axis and the hand lands on the wrong one), push the lever alone."""
    yield from hinge.sweep(ex, st, jname, qg, sgn)
    if sgn * (geo.joint_qpos(ex.sim, jname) - qg) <= 0:
        ex.log.append(f"knob {jname} stalled: pushing its lever")
        yield from hinge.sweep(ex, st, jname, qg, sgn, pts=lever_points(ex, jname))
