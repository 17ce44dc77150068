"""Lay an upright object down on an inclined shelf (the wine rack): a region whose site
box is tilted well off level takes the object lying along its long side."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN
from srwm.labeling.sources.expert.control import rot
from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.taskspec import GoalLeaf


def lying_place(ex, st):
    """For an `on` step whose region is an inclined site (its box tilted more than 30 degrees
    off level: a rack shelf), (site position (3,), lay direction e (2,), tip axis h (2,)):
    the object is laid down along the region's long horizontal side, its base end along e
    (away from the robot), tipped about h. None for any other step."""
    if st is None or st.kind != "pick_place" or st.leaf is None or st.leaf.predicate != "on":
        return None
    site = ex.inner.object_sites_dict.get(st.goal)
    if site is None:
        return None
    model, data = geo.raw(ex.sim)
    sid = model.site(site.name).id
    M = data.site_xmat[sid].reshape(3, 3)
    if M[2, 2] > np.cos(np.radians(ex.cfg.lay_min_tilt_deg)):
        return None
    size = np.asarray(site.size, dtype=float)
    k = max((0, 1), key=lambda i: size[i] * np.linalg.norm(M[:2, i]))  # longest level-ish side
    e = M[:2, k] / np.linalg.norm(M[:2, k])
    p = np.array(data.site_xpos[sid])
    if e @ (p[:2] - np.asarray(ex.robot.base_pos)[:2]) < 0:
        e = -e
    return p, e, np.array([-e[1], e[0]])


def lay_down(ex, name: str, leaf: GoalLeaf):
    """Lay a held upright object down on an inclined shelf (see `lying_place`): lift clear,
    tip it about h until its axis runs along the shelf with the held end `lay_tilt_deg`
    raised (the hand stays above the shelf), lower it over the region until it touches, let
    go and back the hand out along its axis. The object rolls the last centimetre into the
    shelf's lip. (Dropped from more than ~1.5 cm it bounces off: the rack's contacts are stiff.)"""
    cfg = ex.cfg
    tilt = np.radians(cfg.lay_tilt_deg)
    p, e, h = lying_place(ex, ex.current)
    model, data = geo.raw(ex.sim)
    b = ex.body_id(name)
    a_now = np.array(data.xmat[b]).reshape(3, 3)[:, 2]  # base -> top
    if a_now[2] < 0.8:
        raise LeafFailed(f"{name} is not upright in the hand: cannot lay it down")
    pts = ex.cloud(b)
    along = (pts - data.xpos[b]) @ a_now
    L = float(along.max())
    radius = float(np.linalg.norm((pts - data.xpos[b]) - along[:, None] * a_now, axis=1).max())
    E = np.array([*e, 0.0])
    a_goal = -E * np.cos(tilt) + np.array([0, 0, 1.0]) * np.sin(tilt)
    ax = np.cross(a_now, a_goal)
    R_goal = rot(ax, float(np.arccos(np.clip(a_now @ a_goal, -1, 1)))) @ ex.eef_mat()
    # the shelf rises on one side of the region (toward its back): aim the axis half a radius
    # up the slope from the region's centre line so the object rolls the last bit into the
    # lip; and shifted toward its base end, which keeps the arm at the other end unfolded
    zs = {sg: ex.surface_z([p[:2] + sg * 0.03 * h], p[2] + 0.25, skip=(name,)) for sg in (1, -1)}
    up = max((1, -1), key=lambda sg: -np.inf if zs[sg] is None else zs[sg]) * h
    mid_xy = p[:2] + up * 0.5 * (radius + 0.005) + e * cfg.lay_shift
    z_s = ex.surface_z([mid_xy + t * e for t in (-0.04, 0.0, 0.04)], p[2] + 0.25, skip=(name,))
    z_s = p[2] if z_s is None else z_s
    base_goal = np.array([*mid_xy, z_s + radius]) - a_goal * L / 2  # body origin once laid down

    def servo(lift, **kw):
        """Bring the object's origin to base_goal + lift (closed loop on where it is in the hand)."""
        for _ in range(3):
            err = base_goal + [0, 0, lift] - np.array(data.xpos[b])
            if np.linalg.norm(err) < 0.006:
                break
            yield from ex.move(ex.eef_pos() + err, R_goal, CLOSE, **kw)

    eef = ex.eef_pos()
    z_safe = max(ex.cruise_z(eef, base_goal[:2], exclude=(name,)) + L, eef[2] + 0.05)
    yield from ex.move([*eef[:2], z_safe], None, CLOSE, tol=0.015, max_steps=80)
    yield from ex.move([*eef[:2], z_safe], R_goal, CLOSE, tol=0.02, rot_tol=0.05, max_steps=120)
    travel = ex.eef_pos() + (base_goal - np.array(data.xpos[b]))
    yield from ex.move([*travel[:2], ex.eef_pos()[2]], R_goal, CLOSE, tol=0.01, max_steps=200)
    yield from servo(0.06, tol=0.006, max_steps=80, v_max=cfg.v_fine)
    yield from servo(0.012, tol=0.004, max_steps=60, v_max=0.15, stop=lambda: ex.touching(name))
    if not ex.touching(name):
        yield from ex.move(ex.eef_pos() - [0, 0, 0.03], R_goal, CLOSE, tol=0.004, max_steps=40,
                             v_max=0.1, stop=lambda: ex.touching(name))
    yield from ex.hold(cfg.release_steps, OPEN, R_goal)
    back = -(ex.eef_mat() @ np.array([0, 0, 1.0]))  # out along the hand's approach axis
    yield from ex.move(ex.eef_pos() + back * 0.08, R_goal, OPEN, tol=0.015, max_steps=50)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.06], R_goal, OPEN, tol=0.015, max_steps=40)


