"""Hinged parts (a door, a knob's lever): push the part's trailing face along its arc."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN
from srwm.labeling.sources.expert.control import rot
from srwm.labeling.sources.expert.skills import grasp


def is_shut(ex, fobj, jname, q) -> bool:
    """The door is less than `door_pull_until` open from its closed range: too shut for a
    hand to get behind it."""
    art = fobj.object_properties["articulation"]
    lo, hi = min(art["default_close_ranges"]), max(art["default_close_ranges"])
    return min(abs(q - lo), abs(q - hi)) < ex.cfg.door_pull_until or lo <= q <= hi


def push_band(ex, jname, sgn, pts):
    """(band of `pts` the push meets: near 0.7 of the part's reach and near its top, their
    unit push tangents, the push height zc, the radius r)."""
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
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
    return band, tang, zc, r


def sweep(ex, st, jname, qg, sgn, pts=None):
    """Door / knob: push the part's trailing face (of `pts`, default the whole part) along its
    arc about the hinge axis."""
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    pts = ex.part_cloud(jname) if pts is None else pts
    band, tang, zc, r = push_band(ex, jname, sgn, pts)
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
    seen = []
    for _ in range(ex.cfg.fixture_steps):
        q = geo.joint_qpos(ex.sim, jname)
        if sgn * (q - qg) > 0:
            break
        seen.append(q)
        if len(seen) > ex.cfg.sweep_stall_steps and abs(q - seen.pop(0)) < 0.005:
            break  # the hand slides past or pushes on nothing that turns
        ang = (q - q0) + sgn * lead
        tgt = anchor + rot(axis, ang) @ contact0
        tgt[2] = zc
        yield ex.action(tgt, yaw, CLOSE, ex.cfg.v_fine)
    # retreat: back off along the push direction's reverse, then up
    q = geo.joint_qpos(ex.sim, jname)
    back = rot(axis, q - q0) @ t_mean
    yield from ex.move(ex.eef_pos() - back * 0.04, yaw, CLOSE, tol=0.01, max_steps=30)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.1], yaw, CLOSE, tol=0.015, max_steps=40)




def pull_open(ex, st, jname, qg, sgn):
    """Door that starts shut (nothing to push from inside): pinch its handle bar from the
    front, fingers closing across the bar, and pull it round the hinge -- the hand following
    the arc and turning with the door -- until open or stalled; let go and back out."""
    cfg = ex.cfg
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    pts = ex.part_cloud(jname)
    rel = pts - anchor
    far = pts[np.argmax(np.linalg.norm(rel - (rel @ axis)[:, None] * axis, axis=1))]  # the free edge
    u = np.cross(axis * sgn, far - anchor)  # where the free edge goes when the door opens
    u[2] = 0
    u /= np.linalg.norm(u)
    hc, _ = ex.handle(jname, u)
    closing = np.cross(axis, u)  # across a bar that runs along the hinge
    R0 = ex.frame_for_near(-u, closing)
    yield from grasp.pinch_handle(ex, jname, u, hc, R0, cfg.door_standoff)
    q0 = geo.joint_qpos(ex.sim, jname)
    g0 = ex.eef_pos() - anchor
    r = float(np.linalg.norm(g0 - (g0 @ axis) * axis))
    lead = min(0.25, 0.03 / max(r, 1e-3))
    seen = []
    for _ in range(cfg.fixture_steps):
        q = geo.joint_qpos(ex.sim, jname)
        if sgn * (q - qg) > 0:
            break
        seen.append(q)
        if len(seen) > 30 and abs(q - seen.pop(0)) < 0.01:
            break  # stalled (slipped off, or the arm at its reach): let the next attempt go on
        # the hand keeps its heading: the round bar turns in the pinch as the door swings
        yield ex.action(anchor + rot(axis, (q - q0) + sgn * lead) @ g0, R0, CLOSE, cfg.v_fine)
    R = R0
    yield from ex.hold(cfg.release_steps, OPEN, R)
    yield from ex.move(ex.eef_pos() - R[:, 2] * 0.08, R, OPEN, tol=0.015, max_steps=50)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.08], ex.current_yaw_safe(), OPEN, tol=0.02, rot_tol=0.15,
                       max_steps=60)
