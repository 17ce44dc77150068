"""Hinged parts (a door, a knob's lever): push the part's trailing face along its arc."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE
from srwm.labeling.sources.expert.control import rot


def sweep(ex, st, jname, qg, sgn):
    """Door / knob: push the part's trailing face along its arc about the hinge axis."""
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    pts = ex.part_cloud(jname)
    rel = pts - anchor
    along = rel @ axis
    radial = rel - along[:, None] * axis
    rad = np.linalg.norm(radial, axis=1)
    zmax = float(pts[:, 2].max())
    hgt = zmax - float(pts[:, 2].min())
    zc = zmax - min(0.03, 0.3 * hgt)
    r = 0.7 * float(rad.max())
    band = pts[(np.abs(rad - r) < 0.025) & (np.abs(pts[:, 2] - zc) < max(0.02, 0.2 * hgt))]
    if len(band) < 3:  # sparse geometry: the points nearest the chosen radius and height
        band = pts[np.argsort(np.abs(rad - r) + np.abs(pts[:, 2] - zc))[:8]]
    tang = np.cross(axis * sgn, band - anchor)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-9
    t_mean = tang.mean(0)
    t_mean /= np.linalg.norm(t_mean)
    trail = band[np.argmin(band @ t_mean)]  # the face the push meets first
    p = trail - t_mean * 0.03
    p[2] = zc
    yaw = ex.yaw_for_closing(np.cross([0, 0, 1.0], t_mean)[:2])  # fingers side by side facing the push
    if ex.prev[6] < 0:
        yield from ex.hold(8, CLOSE)
    yield from ex.approach_from_above(p, yaw, CLOSE)
    q0 = geo.joint_qpos(ex.sim, jname)
    contact0 = trail - anchor
    lead = min(0.25, 0.03 / max(r, 1e-3))
    for _ in range(ex.cfg.fixture_steps):
        q = geo.joint_qpos(ex.sim, jname)
        if sgn * (q - qg) > 0:
            break
        ang = (q - q0) + sgn * lead
        tgt = anchor + rot(axis, ang) @ contact0
        tgt[2] = zc
        yield ex.action(tgt, yaw, CLOSE, ex.cfg.v_fine)
    # retreat: back off along the push direction's reverse, then up
    q = geo.joint_qpos(ex.sim, jname)
    back = rot(axis, q - q0) @ t_mean
    yield from ex.move(ex.eef_pos() - back * 0.04, yaw, CLOSE, tol=0.01, max_steps=30)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.1], yaw, CLOSE, tol=0.015, max_steps=40)


