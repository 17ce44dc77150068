"""Drawers (slide joints): pull one open by its handle (hook a handle too low over the table
to pinch), push it shut; a pull the arm cannot finish (its wrist against a fixture beside
the cabinet) is finished from inside the opened drawer; before opening, make room -- move
an object a later step picks up from under the drawer's path."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN
from srwm.labeling.sources.expert.skills import grasp, place


def pull_open(ex, st, jname, qg, sgn):
    """Drawer: turn the hand horizontal, pinch the handle bar top-and-bottom, pull, release."""
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    u = sgn * axis
    u[2] = 0
    u /= np.linalg.norm(u)
    hc, t = ex.handle(jname, u)
    R = ex.frame_for_near(-u, np.array([0, 0, 1.0]))
    yield from grasp.pinch_handle(ex, jname, u, hc, R, 0.12)
    q0 = geo.joint_qpos(ex.sim, jname)
    goal = ex.eef_pos() + u * (abs(qg - q0) + 0.01)
    yield from ex.move(goal, R, CLOSE, tol=0.004, max_steps=150, v_max=ex.cfg.v_fine,
                         stop=lambda: sgn * (geo.joint_qpos(ex.sim, jname) - qg) > 0)
    reached = sgn * (geo.joint_qpos(ex.sim, jname) - qg) > 0
    yield from ex.hold(ex.cfg.release_steps, OPEN, R)
    yield from ex.move(ex.eef_pos() + u * 0.08, R, OPEN, tol=0.015, max_steps=50)
    if not reached:  # the arm was stopped: the hand may still be at the drawer's front, so up before turning
        yield from ex.move(ex.eef_pos() + [0, 0, 0.06], None, OPEN, tol=0.015, max_steps=40)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.08], ex.current_yaw_safe(), OPEN, tol=0.02, rot_tol=0.15,
                         max_steps=60)


def handle_low(ex, jname: str, u) -> bool:
    """The handle of a shut drawer is too low over the table for the level pinch: its hand,
    closing top-and-bottom, reaches 10 cm below the bar (a cabinet's bottom drawer, 4.6 cm
    up). The table is read under the bar's front, looking through the objects (only the
    fixture's own geometry decides)."""
    hc, t = ex.handle(jname, u)
    z = ex.surface_z([hc[:2] + u[:2] * (t / 2 + 0.02)], hc[2], skip=tuple(ex.inner.objects_dict))
    return z is not None and hc[2] - z < ex.cfg.hook_max_height


def hook_open(ex, st, jname, qg, sgn):
    """Drawer with a low handle: the closed fingers, pitched down toward the cabinet with the
    hand up and out in front (clear of the table below and of the handle above), come down
    behind the handle bar and pull it out, pressing down so they stay behind it."""
    cfg = ex.cfg
    _, axis = geo.joint_axis_world(ex.sim, jname)
    u = sgn * axis
    u[2] = 0
    u /= np.linalg.norm(u)
    side = np.array([-u[1], u[0], 0.0])
    tilt = np.radians(cfg.hook_tilt_deg)
    a = -u * np.sin(tilt) - np.array([0, 0, 1.0]) * np.cos(tilt)  # approach axis: down and in
    R = ex.frame_for_near(a, side)
    tip = 0.009  # the fingertips ahead of the eef site along the approach axis
    w = ex.handle_points(jname, u)
    hc, t = ex.handle(jname, u, w)
    hook = hc - u * (t / 2 + cfg.hook_behind)
    hook[2] = float(w[:, 2].max()) - cfg.hook_depth
    p = hook - a * tip
    pre = p - a * 0.06
    ex.log.append(f"hook {st.target} open by its low handle")
    if ex.prev[6] < 0:
        yield from ex.hold(8, CLOSE)
    eef = ex.eef_pos()
    z_cruise = max(ex.cruise_z(eef, pre), pre[2] + 0.05)
    yield from ex.move([*eef[:2], max(eef[2], z_cruise)], None, CLOSE, tol=0.02, max_steps=60)
    yield from ex.move([*pre[:2], max(eef[2], z_cruise)], R, CLOSE, tol=0.015, rot_tol=0.1, max_steps=150)
    yield from ex.move(pre, R, CLOSE, tol=0.008, rot_tol=0.06, max_steps=100)
    yield from ex.move(p, R, CLOSE, tol=0.004, max_steps=80, v_max=cfg.v_fine)
    for _ in range(cfg.fixture_steps):
        if sgn * (geo.joint_qpos(ex.sim, jname) - qg) > 0:
            break
        yield ex.action(ex.eef_pos() + u * 0.02 - np.array([0, 0, cfg.hook_press]), R, CLOSE, cfg.v_fine)
    # back along the fingers (up and out, over the bar), then up and turn level
    yield from ex.move(ex.eef_pos() - a * 0.05, R, CLOSE, tol=0.01, max_steps=40)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.06], ex.current_yaw_safe(), CLOSE, tol=0.02, rot_tol=0.15,
                       max_steps=60)


def front_panel(ex, jname: str, u) -> np.ndarray:
    """World points of the drawer's front panel: of the part's geoms reaching within 6 cm of
    its outermost point along u (the handle, the panel), the broadest across u."""
    b = geo.joint_body(ex.sim, jname)
    ex.part_cloud(jname)
    _, data = geo.raw(ex.sim)
    ws = [loc @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g] for g, loc in zip(ex.clouds[("part", b)].geoms,
                                                                                       ex.clouds[("part", b)].local)]
    u_max = max(float((w @ u).max()) for w in ws)
    side = np.array([-u[1], u[0], 0.0])
    near = [w for w in ws if float((w @ u).max()) > u_max - 0.06]
    return max(near, key=lambda w: float(np.ptp(w @ side)) * float(np.ptp(w[:, 2])))


def drag_from_inside(ex, st, jname, qg, sgn):
    """Finish opening a drawer already out far enough for the fingers to get in behind its
    front: closed fingers, top down, side by side along the front panel's inner face, drag it
    the rest of the way. The arm is then above the scene, not reaching out level with the
    drawer (the wrist of a level pull met a wine rack beside the cabinet)."""
    _, axis = geo.joint_axis_world(ex.sim, jname)
    u = sgn * axis
    u[2] = 0
    u /= np.linalg.norm(u)
    side = np.array([-u[1], u[0], 0.0])
    panel = front_panel(ex, jname, u)
    inner = float((panel @ u).min())
    part = ex.part_cloud(jname)
    z = max(float(panel[:, 2].max()) - 0.03, float(part[:, 2].min()) + 0.015)
    p = side * float((panel @ side).mean()) + u * (inner - 0.015)
    p[2] = z
    yaw = ex.yaw_for_closing(side[:2])
    ex.log.append(f"drag {st.target} open from inside")
    if ex.prev[6] < 0:
        yield from ex.hold(8, CLOSE)
    yield from ex.approach_from_above(p, yaw, CLOSE)
    q = geo.joint_qpos(ex.sim, jname)
    yield from ex.move(ex.eef_pos() + u * (abs(qg - q) + 0.015), yaw, CLOSE, tol=0.004, max_steps=100,
                       v_max=ex.cfg.v_fine, stop=lambda: sgn * (geo.joint_qpos(ex.sim, jname) - qg) > 0)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.08], yaw, CLOSE, tol=0.02, max_steps=50)


def push_shut(ex, st, jname, qg, sgn):
    """Drawer: with the gripper closed and the hand pitched 45 degrees toward the slide (the
    forearm up and back, clear of the cabinet above and of the scene behind), push the front
    in until shut."""
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    u = sgn * axis  # direction the part must move
    u[2] = 0
    u /= np.linalg.norm(u)
    hc, t = ex.handle(jname, -u)
    a = u - np.array([0, 0, 1.0])
    R = ex.frame_for_near(a / np.linalg.norm(a), np.array([-u[1], u[0], 0.0]))
    if ex.prev[6] < 0:
        yield from ex.hold(8, CLOSE)
    front = hc - u * 0.08
    eef = ex.eef_pos()
    z_cruise = max(ex.cruise_z(eef, front), front[2] + 0.05)
    yield from ex.move([*eef[:2], max(eef[2], z_cruise)], None, CLOSE, tol=0.02, max_steps=60)
    yield from ex.move([*front[:2], max(eef[2], z_cruise)], R, CLOSE, tol=0.015, rot_tol=0.1, max_steps=150)
    yield from ex.move(front, R, CLOSE, tol=0.008, rot_tol=0.06, max_steps=100)
    z = front[2]
    for _ in range(ex.cfg.fixture_steps):
        q = geo.joint_qpos(ex.sim, jname)
        if sgn * (q - qg) > 0:
            break
        hc, t = ex.handle(jname, -u)
        tgt = hc - u * (t / 2 + 0.012) + u * min(0.04, abs(qg - q) + 0.015)
        tgt[2] = z
        yield ex.action(tgt, R, CLOSE, ex.cfg.v_fine)
    yield from ex.move(ex.eef_pos() - u * 0.08, R, CLOSE, tol=0.015, max_steps=50)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.08], ex.current_yaw_safe(), CLOSE, tol=0.02,
                         rot_tol=0.15, max_steps=60)


def make_room(ex, st):
    """Before pulling a part out (a drawer), move each object a later step must pick up from
    under the part's path to a free spot on the table: once open, the part would hang over
    it and leave the hand no way down to it (the bowl in front of the cabinet)."""
    jname, fobj, state = ex.fixture_step(st)
    if not geo.is_slide(ex.sim, jname):
        return
    q = geo.joint_qpos(ex.sim, jname)
    _, axis = geo.joint_axis_world(ex.sim, jname)
    part = ex.part_cloud(jname)
    shift = axis * (ex.q_goal(fobj, state, q) - q)
    swept = np.concatenate([part + f * shift for f in np.linspace(0, 1, 6)])
    z_part = float(part[:, 2].min())
    later = ex.steps[ex.steps.index(st) + 1:] if st in ex.steps else []
    for nxt in later:
        if nxt.kind != "pick_place" or ex.step_satisfied(nxt):
            continue
        name = nxt.target
        sh = ex.shape(name)
        R = 0.5 * max(sh.length, sh.width)
        if sh.top > z_part or np.linalg.norm(swept[:, :2] - sh.center, axis=1).min() > R + 0.05:
            continue
        spot = room_spot(ex, name, swept, R)
        if spot is None:
            ex.log.append(f"no free spot to move {name} out from under {st.target}")
            continue
        ex.log.append(f"move {name} out from under {st.target}")
        ok = yield from grasp.pick(ex, name)
        if not ok:
            continue
        origin = spot + (ex.obj_pos(name)[:2] - ex.shape(name).center)
        yield from place.put_down(ex, name, origin, sh.bottom)


def room_spot(ex, name: str, swept: np.ndarray, R: float):
    """Nearest table spot (footprint centre xy) for object `name` that is clear of the swept
    part by a hand's width and of every other object, on the same table surface; or None."""
    sh = ex.shape(name)
    others = ex.obstacle_points(exclude=(name,))
    others = others[others[:, 2] < sh.top + 0.12] if len(others) else others
    for r in np.arange(0.04, 0.30, 0.02):
        best = None
        for ang in np.linspace(-np.pi, np.pi, 24, endpoint=False):
            c = sh.center + r * np.array([np.cos(ang), np.sin(ang)])
            if np.linalg.norm(swept[:, :2] - c, axis=1).min() < R + 0.08:
                continue
            if len(others) and np.linalg.norm(others[:, :2] - c, axis=1).min() < R + 0.04:
                continue
            z = ex.surface_z([c], sh.top + 0.05, skip=(name,))
            if z is None or abs(z - sh.bottom) > 0.01:
                continue
            d_robot = float(np.linalg.norm(c - np.asarray(ex.robot.base_pos)[:2]))
            if best is None or d_robot < best[0]:
                best = (d_robot, c)
        if best is not None:
            return best[1]
    return None
