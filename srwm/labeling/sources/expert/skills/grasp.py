"""Top-down grasps: across the narrow side of what fits the fingers, a narrow section of a
wide solid (a handle, a neck: the moka pot), or the rim of a wide hollow object (bowl,
plate) on a side clear of the scene; a hollow object under an overhang is first slid out
(`slide_clear`). `pick` retries a missed grasp."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, GRIPPER_MAX_OPENING, OPEN
from srwm.labeling.sources.expert.control import wrap
from srwm.labeling.sources.expert.skills import lay_down


def grasp_plan(ex, name: str):
    """(grasp point, closing-axis yaw) for a top-down grasp of object `name`."""
    sh = ex.shape(name)
    eef = ex.eef_pos()
    if sh.width <= GRIPPER_MAX_OPENING - ex.cfg.grasp_width_margin:
        # across the narrow side, at the centre
        p = np.array([*sh.center, max(sh.bottom + 0.015, sh.top - ex.cfg.grasp_depth)])
        if sh.height > ex.cfg.tall_height:
            p[2] = sh.top - ex.cfg.tall_grasp_depth
        axis = sh.short_axis
        others = ex.obstacle_points(exclude=(name,))
        if ex.gripper_hits(p, axis, others):
            p, axis = clear_across(ex, name, p, others)
        yaw = ex.yaw_for_closing(axis)
    elif not ex.hollow(name) and (sec := section_grasp(ex, name)) is not None:
        p, d = sec  # a solid object too wide overall: pinch a narrow part (a handle, a neck)
        yaw = ex.yaw_for_closing(d)
    else:
        # wide hollow object (bowl, plate): pinch the rim where the fingers and hand
        # are clear of the other objects, preferring the side facing the gripper
        others = ex.obstacle_points(exclude=(name,))
        d_eef = eef[:2] - sh.center
        ang_eef = np.arctan2(d_eef[1], d_eef[0])
        best = None
        for ang, q, d in rim_sides(ex, name, ang_eef):
            hits = ex.gripper_hits(q, d, others) + 10 * ex.overhead_blocked(q, d, skip=(name,), hand_top=0.4)
            cost = hits * 10.0 + abs(wrap(ang - ang_eef))
            if best is None or cost < best[0]:
                best = (cost, q, d)
        _, p, d = best
        yaw = ex.yaw_for_closing(d)
    return p, yaw


def clear_across(ex, name: str, p, others):
    """(grasp point, closing axis) across the narrow side of a small object whose straight
    grasp would bring the hand into a neighbour (a carton beside a flat box): the closing axis
    turned up to `across_turn_deg` off the short side, the point slid along the long side,
    for the fewest hits while the object still fits between the fingers; straight on ties."""
    sh = ex.shape(name)
    xy = ex.cloud(ex.body_id(name))[:, :2] - sh.center
    room = GRIPPER_MAX_OPENING - ex.cfg.grasp_width_margin
    best = (ex.gripper_hits(p, sh.short_axis, others), 0.0, p, sh.short_axis)
    slide = max(0.0, 0.5 * sh.length - 0.02)
    turn = np.radians(ex.cfg.across_turn_deg)
    for th in np.linspace(-turn, turn, 9):
        c = np.cos(th) * sh.short_axis + np.sin(th) * sh.long_axis
        proj = xy @ c
        if proj.max() - proj.min() > room:
            continue
        for sl in np.linspace(-slide, slide, 5):
            q = np.array([*(sh.center + sl * sh.long_axis), p[2]])
            hits = ex.gripper_hits(q, c, others)
            cost = abs(th) + abs(sl) * 10
            if (hits, cost) < best[:2]:
                best = (hits, cost, q, c)
    if best[3] is not sh.short_axis:
        ex.log.append(f"grasp {name} turned {np.degrees(np.arctan2(best[3] @ sh.long_axis, best[3] @ sh.short_axis)):.0f} deg "
                      f"clear of a neighbour ({best[0]} hits)")
    return best[2], best[3]


def rim_sides(ex, name: str, ang0: float = 0.0, shift=(0.0, 0.0), n: int = 24):
    """(angle, rim grasp point, closing axis xy) around a hollow object, its cloud moved by
    `shift` (xy), angles starting at ang0."""
    sh = ex.shape(name)
    pts = ex.cloud(ex.body_id(name))
    c = sh.center + np.asarray(shift)
    # the inner floor: a shallow bowl's floor is where the inner fingertip would press at
    # the usual depth under the rim (the finger, not its pad, then meets the wall)
    mid = pts[np.linalg.norm(pts[:, :2] - sh.center, axis=1) < 0.2 * min(sh.length, sh.width) + 0.005]
    z_floor = float(mid[:, 2].max()) + ex.cfg.rim_floor_clear if len(mid) else -np.inf
    for ang in ang0 + np.linspace(-np.pi, np.pi, n, endpoint=False):
        d = np.array([np.cos(ang), np.sin(ang)])
        proj = (pts[:, :2] - sh.center) @ d
        r = float(proj.max())
        rim = pts[proj > r - 0.02]
        z_top = float(rim[:, 2].max())
        z = max(z_top - ex.cfg.rim_depth, sh.bottom + 0.008)
        if z_floor > z:
            z = min(z_floor, z_top - 0.006)
        q = np.array([*(c + d * (r - ex.cfg.rim_inset)), z])
        yield ang, q, d


def rim_reachable(ex, name: str, shift=(0.0, 0.0), others=None) -> bool:
    """Some rim side (object moved by `shift`) where the fingers are clear and the hand can come
    straight down: nothing over its whole footprint column (an open drawer over the bowl)."""
    others = ex.obstacle_points(exclude=(name,)) if others is None else others
    return any(ex.gripper_hits(q, d, others) == 0
               and ex.overhead_blocked(q, d, skip=(name,), hand_top=0.4) == 0
               for _, q, d in rim_sides(ex, name, shift=shift, n=12))


def slide_clear(ex, name: str):
    """A hollow object whose rim the hand cannot come down to (something over it): hook the
    closed fingers inside it against the wall ahead and drag it out, the shortest way that
    leaves a rim side clear. Returns False when no such drag is found."""
    sh = ex.shape(name)
    pts = ex.cloud(ex.body_id(name))
    others = ex.obstacle_points(exclude=(name,))
    d_eef = ex.eef_pos()[:2] - sh.center
    ang_eef = np.arctan2(d_eef[1], d_eef[0])
    best = None
    for ang in ang_eef + np.linspace(-np.pi, np.pi, 12, endpoint=False):
        e = np.array([np.cos(ang), np.sin(ang)])
        r = float(((pts[:, :2] - sh.center) @ e).max())
        hook = sh.center + e * (r - 0.026)
        # the floor under the finger tips there, and the rim to keep them well below
        under = pts[np.linalg.norm(pts[:, :2] - hook, axis=1) < 0.008]
        zf = max((float(under[:, 2].max()) if len(under) else sh.bottom) + 0.006, sh.top - 0.02)
        if zf > sh.top - 0.012:
            continue
        q = np.array([*hook, zf])
        side = np.array([-e[1], e[0]])  # closing axis across the drag: hand long side across it
        if ex.gripper_hits(q, side, others) or ex.overhead_blocked(q, side, skip=(name,), hand_top=0.4):
            continue
        for s in (0.03, 0.05, 0.07, 0.09, 0.11):
            # dragged 2 cm past the first clear spot (friction, slip), and not into anything
            near = others[(np.linalg.norm(others[:, :2] - (sh.center + (s + 0.02) * e), axis=1) < r + 0.015)
                          & (others[:, 2] < sh.top + 0.01)] if len(others) else others
            if len(near):
                break
            if rim_reachable(ex, name, shift=s * e, others=others):
                cost = s + 0.01 * abs(wrap(ang - ang_eef))
                if best is None or cost < best[0]:
                    best = (cost, q, e, s, side)
                break
    if best is None:
        return False
    _, q, e, s, side = best
    ex.log.append(f"slide {name} {s:.2f} m out from under an overhang")
    yaw = ex.yaw_for_closing(side)
    if ex.gripper_opening() > 0.01:
        yield from ex.hold(ex.cfg.grip_steps, CLOSE)
    yield from ex.approach_from_above(q, yaw, CLOSE)
    yield from ex.move(ex.eef_pos() + [*(e * (s + 0.02)), 0.0], yaw, CLOSE, tol=0.006, max_steps=120,
                         v_max=ex.cfg.v_fine)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.08], yaw, CLOSE, tol=0.015, max_steps=50)
    return True


def section_grasp(ex, name: str, open_half: float = 0.04):
    """(grasp point, closing axis xy) pinching the part of a wide solid object that fits
    between the fingers, with the open fingers and the hand clear of the rest of it and of
    the scene; nearest the centre of mass first. None when no part fits."""
    model, data = geo.raw(ex.sim)
    pts = ex.cloud(ex.body_id(name))
    com = np.array(data.xipos[ex.body_id(name)][:2])
    others = ex.obstacle_points(exclude=(name,))
    sh = ex.shape(name)
    xy = pts[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    best = None
    for ang in np.linspace(0, np.pi, 12, endpoint=False):
        d = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([-d[1], d[0]])
        for cx in np.arange(lo[0], hi[0] + 1e-9, 0.01):
            for cy in np.arange(lo[1], hi[1] + 1e-9, 0.01):
                c = np.array([cx, cy])
                rel = xy - c
                u, v = rel @ d, rel @ n
                band = np.abs(v) < 0.012
                inner = band & (np.abs(u) < open_half + 0.015)
                if not inner.any():
                    continue
                ztop = float(pts[inner, 2].max())
                zg = ztop - 0.022
                zr = (pts[:, 2] > zg - 0.012) & band
                sec = zr & (np.abs(u) < open_half)
                if sec.sum() < 3:
                    continue
                us = u[sec]
                if us.max() - us.min() > 2 * open_half - 0.014:
                    continue
                # nothing of the object where the open fingers come down, nor under the hand
                fing = zr & (np.abs(u) >= open_half - 0.004) & (np.abs(u) < open_half + 0.02)
                hand = (np.abs(u) < 0.11) & (np.abs(v) < 0.035) & (pts[:, 2] > zg + 0.035)
                if fing.any() or hand.any():
                    continue
                g = c + d * (us.max() + us.min()) / 2
                q = np.array([*g, zg])
                if ex.gripper_hits(q, d, others):
                    continue
                cost = float(np.linalg.norm(g - com))
                if best is None or cost < best[0]:
                    best = (cost, q, d)
    return None if best is None else (best[1], best[2])


def pick(ex, name: str):
    cfg = ex.cfg
    for attempt in range(cfg.max_attempts):
        if ex.holding(name):
            return True
        if (ex.shape(name).width > GRIPPER_MAX_OPENING - ex.cfg.grasp_width_margin and ex.hollow(name)
                and not rim_reachable(ex, name)):
            yield from slide_clear(ex, name)
        gp, yaw = grasp_plan(ex, name)
        sh = ex.shape(name)
        lay = lay_down.lying_place(ex, ex.current)
        if lay is not None and sh.length - sh.width < 0.01:
            # a round object to be laid down: fingers across the axis it will be tipped about
            yaw = ex.yaw_for_closing(lay[2])
        eef = ex.eef_pos()
        z_cruise = max(ex.cruise_z(eef, gp, exclude=()), gp[2] + 0.08)
        if ex.prev[6] > 0 or ex.gripper_opening() < 0.06:
            yield from ex.hold(6, OPEN)
        if eef[2] < z_cruise - 0.02 and np.linalg.norm(eef[:2] - gp[:2]) > 0.03:
            yield from ex.move([*eef[:2], z_cruise], None, OPEN, tol=0.02, max_steps=60)
        yield from ex.move([*gp[:2], z_cruise], yaw, OPEN, tol=0.01, max_steps=150)
        yield from ex.move([*gp[:2], gp[2] + 0.04], yaw, OPEN, tol=0.008, max_steps=60)
        gp, yaw2 = grasp_plan(ex, name)  # re-read: the object may have been nudged
        yield from ex.move(gp, yaw, OPEN, tol=0.006, max_steps=60, v_max=cfg.v_fine)
        yield from ex.hold(cfg.grip_steps, CLOSE, yaw)
        lift = ex.eef_pos() + [0, 0, cfg.lift_after_grasp]
        yield from ex.move(lift, yaw, CLOSE, tol=0.01, max_steps=30, v_max=cfg.v_fine)
        if ex.holding(name):
            return True
        ex.log.append(f"grasp of {name} failed (attempt {attempt + 1})")
        yield from ex.hold(8, OPEN, yaw)
        yield from ex.move(ex.eef_pos() + [0, 0, 0.06], yaw, OPEN, tol=0.01, max_steps=30)
    return False


def pinch_handle(ex, jname: str, u, hc, R, standoff: float):
    """Pinch a fixture's handle bar (centre `hc`) in frame R: open the hand, come over at cruise
    height to `standoff` in front of the bar along `u`, advance to the bar (re-read: the approach
    can nudge the part) and close. Drawers and shut doors both start this way."""
    if ex.gripper_opening() < 0.06:
        yield from ex.hold(8, OPEN)
    front = hc + u * standoff
    eef = ex.eef_pos()
    z_cruise = max(ex.cruise_z(eef, front), front[2] + 0.05)
    yield from ex.move([*eef[:2], max(eef[2], z_cruise)], None, OPEN, tol=0.02, max_steps=60)
    yield from ex.move([*front[:2], max(eef[2], z_cruise)], R, OPEN, tol=0.015, rot_tol=0.1, max_steps=150)
    yield from ex.move(front, R, OPEN, tol=0.008, rot_tol=0.06, max_steps=100)
    hc, _ = ex.handle(jname, u)
    yield from ex.move(hc - u * 0.004, R, OPEN, tol=0.005, max_steps=80, v_max=ex.cfg.v_fine)
    yield from ex.hold(ex.cfg.grip_steps, CLOSE, R)
