"""Side entry: put an object into a container region that is closed from above.

A region whose own container covers it (a ray up from the region meets the container's
body: a microwave's cavity, the lower board of a shelf) cannot take a top-down place.
The object goes in horizontally through the container's open side instead:

    grasp   the object's trailing part (the side away from the opening) with the hand
            pitched forward, fingers pointing in and down, so that the hand stays behind
            the object and outside the container when the object is in
    carry   at an entry height that clears the container's floor and ceiling, to a stage
            point in front of the opening, then straight in along the entry direction
    release a few millimetres over the floor, as deep as the hand fits (a hand as wide as
            the opening cannot pass its front), back the fingers out along their length
    push    if the goal lies deeper: closed fingertips on the object's trailing face, low
            down so it slides rather than tips, until it is home
    leave   back out and straight up over the container, the hand still pitched (the next
            skill turns it down on its way, see `pick_place_side`)

Where the object ends is searched on a grid over the region: its body origin inside the
region (what LIBERO's `In` tests), the object clear of walls, floor and ceiling, and, for
an articulated container, clear of the door as it will be once shut (so the close step
that follows can shut it); the hand clear of the container wherever it goes.

Functions take the `Expert` instance (`ex`); the skills are generators of actions.
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources.expert.config import CLOSE, OPEN
from srwm.labeling.sources.expert.skills.side_geometry import (
    Occ,
    closed_part_points,
    dense,
    fingertip,
    grasp_clear,
    hand_frame,
    hand_local,
    scene_occ,
    thin,
    trailing_grasps,
)
from srwm.labeling.sources.expert.skills.side_geometry import entry_side  # noqa: F401  (callers read it here)


def plan(ex, name: str, goal: str, info, off=None, R=None):
    """Plan the entry: dict(q, R: pinch point and hand frame; off: eef minus body origin;
    stage, release, goal: body origins; push, R_push: eef position and frame at the end of
    the push home, or None; floor) or None.

    On a grid over the region (in the entry frame: depth s along u, lateral l), a goal is
    where the object is clear of the container and, for an articulated one, of its part as
    shut; a release point is on the same lane, no deeper, where the hand is clear too. Where
    the hand cannot go as deep as the goal (the hand is as wide as the opening), the object is
    let go short of it and pushed home by the closed fingertips on its trailing face, low down
    (so that it slides rather than tips). With `off` and `R` (already holding), only these."""
    cfg = ex.cfg
    vox = cfg.side_voxel
    u = np.asarray(info["u"], float)
    u3 = np.array([*u, 0.0])
    floor, ceil = info["floor"], info["ceil"]
    c = np.array([-u[1], u[0]])
    org = ex.obj_pos(name)
    rel = ex.cloud(ex.body_id(name)) - org
    b_rel, t_rel = float(rel[:, 2].min()), float(rel[:, 2].max())
    room = ceil - floor - (t_rel - b_rel)
    if room < cfg.side_min_room:
        return None
    # entering, the object's bottom this far over the floor
    e = float(np.clip(cfg.side_entry_frac * room, cfg.side_entry_min, cfg.side_entry_max))
    gap = cfg.side_floor_gap
    cands = []
    if off is None:
        for q in trailing_grasps(ex, name, u):
            for tilt in np.radians(cfg.side_tilts_deg):
                Rh = hand_frame(ex, u, tilt)
                if grasp_clear(ex, name, q, Rh, org[2] + b_rel):
                    cands.append((q, Rh, q - org))
    else:
        cands.append((org + off, R, off))
    cen, _, half, _, _ = ex.region_box(goal)
    lo = np.array([*(cen[:2] - half - 0.25), floor - 0.05])
    hi = np.array([*(cen[:2] + half + 0.25), ceil + 0.2])
    occ = scene_occ(ex, name, info["own"], lo, hi)
    occ_door = Occ(closed_part_points(ex, goal), lo, hi, grow=cfg.side_container_grow, vox=vox / 2)
    body = thin(rel[rel[:, 2] > b_rel + 0.012], 300)  # what must clear walls and ceiling
    foot = thin(rel, 300)
    hand = hand_local(ex)
    own_pts = dense(ex, info["own"])
    # the trailing face, low down: where the fingertips push
    s_rel = rel[:, :2] @ u
    zp = b_rel + min(0.035, 0.4 * (t_rel - b_rel))
    face = rel[(np.abs(rel[:, 2] - zp) < 0.012) & (s_rel < s_rel.min() + 0.03)]
    contact = None if len(face) == 0 else np.array(
        [*(u * float((face[:, :2] @ u).min()) + c * float(np.median(face[:, :2] @ c))), zp])
    # the grid: lanes across the opening, depths from short of the region to its back
    corners = cen[:2] + half * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    ss = np.arange((corners @ u).min() - 0.08, (corners @ u).max() + 1e-9, vox)
    ls = np.arange((corners @ c).min(), (corners @ c).max() + 1e-9, vox)
    S, L = np.meshgrid(ss, ls, indexing="ij")  # (ns, nl)
    oz = floor + e - b_rel  # origin z while entering
    cells = np.stack([*(S[..., None] * u + L[..., None] * c).transpose(2, 0, 1), np.full(S.shape, oz)], -1)
    flat = cells.reshape(-1, 3)
    inside = np.all(np.abs(flat[:, :2] - cen[:2]) < half - cfg.side_inside_margin, axis=1).reshape(S.shape)
    body_ok = ~occ.where(flat[:, None] + body[None]).any(1).reshape(S.shape)
    door_ok = ~occ_door.where(flat[:, None] + (foot + [0, 0, -e + gap])[None]).any(1).reshape(S.shape)
    final = inside & body_ok & door_ok
    if not final.any():
        return None
    bad = flat[~final.ravel()][:, :2]
    good = flat[final.ravel()][:, :2]
    depth = np.full(S.shape, -1.0)
    depth[final] = np.linalg.norm(good[:, None] - bad[None], axis=2).min(1) if len(bad) else 1.0
    score = np.where(final, np.minimum(depth, 0.02) - 0.1 * np.linalg.norm(cells[..., :2] - cen[:2], axis=-1), -np.inf)
    push_frames = [hand_frame(ex, u, t) for t in np.radians(cfg.side_push_tilts_deg)]
    lead = int(round(cfg.side_release_lead / vox))  # grid cells
    best = None
    for q, Rh, of in cands:
        H_w = hand @ Rh.T + of  # hand points relative to the body origin
        rel_ok = body_ok.copy()
        rel_ok[rel_ok] = ~occ.where(cells[rel_ok][:, None] + H_w[None]).any(1)
        for k in np.argsort(-score, axis=None)[:40]:
            i, j = np.unravel_index(k, S.shape)
            if not final[i, j]:
                break
            # release: the deepest clear point of the lane within side_release_lead short of the goal
            r = i
            while r >= 0 and i - r <= lead and not rel_ok[r, j] and body_ok[r, j]:
                r -= 1
            if r < 0 or not rel_ok[r, j] or not body_ok[r:i + 1, j].all():
                continue
            o, orl = cells[i, j], cells[r, j]
            sc = float(score[i, j]) - 0.05 * (i - r) * vox
            push = Rp = None
            if r < i:
                if contact is None:
                    continue
                # the fingertips on the trailing face with the object home, the hand clear there
                # and where the push starts; the steeper pitch keeps the wrist up (off an open
                # door beside the way), the flatter one the hand farther back
                for n_p, Rp in enumerate(push_frames):
                    push = o + contact - [0, 0, e - gap] - fingertip(ex, Rp, u3)
                    if not (occ.hits(hand @ Rp.T + push) or occ.hits(hand @ Rp.T + push - u3 * ((o - orl) @ u3))):
                        sc -= 0.004 * n_p
                        break
                else:
                    continue
            if best is not None and sc <= best[0] + 1e-3:  # ties: the earlier (higher, less pitched)
                continue
            st = _stage(orl, u, foot, own_pts, c, cfg.side_stage_gap)
            # the straight way in: object and hand clear at every few cm
            n = int(np.ceil(np.linalg.norm(orl[:2] - st[:2]) / 0.02)) + 1
            if all(occ.hits(body + p) == 0 and occ.hits(H_w + p) == 0 for p in np.linspace(st, orl, n)):
                best = (sc, dict(q=q, R=Rh, off=of, goal=o, release=orl, stage=st, push=push,
                                 R_push=Rp, floor=floor))
    return None if best is None else best[1]


def _stage(o, u, foot, own_pts, c, gap: float):
    """Origin in front of the opening from where the object goes straight in to o: its leading
    side `gap` short of the container's front (the container's nearest point in its lane)."""
    s_obj = foot[:, :2] @ u
    l_obj = foot[:, :2] @ c
    lane = own_pts[(own_pts[:, :2] @ c > o[:2] @ c + l_obj.min() - 0.01)
                   & (own_pts[:, :2] @ c < o[:2] @ c + l_obj.max() + 0.01)]
    s_front = float((lane[:, :2] @ u).min()) if len(lane) else o[:2] @ u
    back = max(0.0, o[:2] @ u + s_obj.max() - (s_front - gap))
    return o - np.array([*u, 0.0]) * back


# ----------------------------------------------------------------- the skill
def _servo_object(ex, name, target_org, R, grip, *, tol=0.005, max_steps=120, v_max=None):
    """Drive the eef so the carried object's body origin goes to target_org (closed loop on
    the object itself, which swings a little in the pinch); False at once if it is dropped."""
    v_max = ex.cfg.v_fine if v_max is None else v_max
    hist = []
    for _ in range(max_steps):
        if not ex.holding(name):
            return False
        err = np.asarray(target_org) - ex.obj_pos(name)
        if np.linalg.norm(err) < tol:
            return True
        p = ex.eef_pos()
        hist.append(p)
        if len(hist) > ex.cfg.stall_steps and np.linalg.norm(p - hist.pop(0)) < 0.002:
            return False
        yield ex.action(p + err, R, grip, v_max)
    return False


def _way_height(ex, name, p_from, p_to, R, off, z_min):
    """Lowest origin z (from z_min up) at which object and hand clear the scene along the
    straight way p_from -> p_to (origins, xy)."""
    rel = ex.cloud(ex.body_id(name)) - ex.obj_pos(name)
    body = thin(rel, 200)
    H_w = hand_local(ex) @ R.T + off
    lo = np.minimum(p_from, p_to) - 0.3
    hi = np.maximum(p_from, p_to) + 0.3
    lo[2], hi[2] = z_min - 0.2, z_min + 0.6
    obst = ex.obstacle_points(exclude=(name,))
    obst = obst[np.all((obst >= lo) & (obst <= hi), axis=1)]
    occ = Occ(obst, lo, hi, grow=ex.cfg.side_way_grow, vox=ex.cfg.side_voxel)
    n = int(np.ceil(np.linalg.norm(np.asarray(p_to[:2]) - p_from[:2]) / 0.02)) + 1
    for z in np.arange(z_min, z_min + 0.4, 0.02):
        pts = [np.array([*xy, z]) for xy in np.linspace(p_from[:2], p_to[:2], n)]
        if all(occ.hits(body + p) == 0 and occ.hits(H_w + p) == 0 for p in pts):
            return float(z)
    return float(z_min + 0.4)


def grasp_trailing(ex, name, q, R):
    """Come down behind the object with the pitched hand and pinch its trailing part."""
    cfg = ex.cfg
    a = R[:, 2]
    pre = q - a * cfg.side_grasp_standoff
    eef = ex.eef_pos()
    z_cruise = max(ex.cruise_z(eef, pre), pre[2] + 0.04)
    if ex.prev[6] > 0 or ex.gripper_opening() < 0.06:
        yield from ex.hold(6, OPEN)
    if eef[2] < z_cruise - 0.02 and np.linalg.norm(eef[:2] - pre[:2]) > 0.03:
        yield from ex.move([*eef[:2], z_cruise], None, OPEN, tol=0.02, max_steps=60)
    yield from ex.move([*pre[:2], z_cruise], R, OPEN, tol=0.01, rot_tol=0.08, max_steps=150)
    yield from ex.move(pre, R, OPEN, tol=0.008, rot_tol=0.05, max_steps=80)
    yield from ex.move(q, R, OPEN, tol=0.005, max_steps=80, v_max=cfg.v_fine)
    yield from ex.hold(cfg.grip_steps, CLOSE, R)
    yield from ex.move(ex.eef_pos() + [0, 0, 0.03], R, CLOSE, tol=0.008, max_steps=30, v_max=cfg.v_fine)
    return ex.holding(name)


def pick_place_side(ex, step, info):
    """Pick the object by its trailing part and carry it in through the open side (`info`
    from `entry_side`). Returns False, having done nothing, where no way in is found (the
    caller falls back to the top-down place); True otherwise (`_run` retries a miss)."""
    cfg = ex.cfg
    name = step.target
    if ex.holding(name):
        R = ex.eef_mat()
        p = plan(ex, name, step.goal, info, off=ex.eef_pos() - ex.obj_pos(name), R=R)
        if p is None:
            return False
    else:
        p = plan(ex, name, step.goal, info)
        if p is None:
            ex.log.append(f"no side entry into {step.goal} for {name}")
            return False
        ok = yield from grasp_trailing(ex, name, p["q"], p["R"])
        if not ok:
            ex.log.append(f"side grasp of {name} failed")
            yield from ex.hold(8, OPEN, p["R"])
            yield from ex.move(ex.eef_pos() - p["R"][:, 2] * 0.06, p["R"], OPEN, tol=0.01, max_steps=30)
            return True
        R = p["R"]
        # re-plan with the grasp as it came out; else the planned goal, with the actual grasp
        off = ex.eef_pos() - ex.obj_pos(name)
        p = plan(ex, name, step.goal, info, off=off, R=R) or {**p, "off": off}
    pushed = "" if p["push"] is None else f", pushed home {float((p['goal'] - p['release'])[:2] @ info['u']):.3f} m"
    ex.log.append(f"side entry of {name} into {step.goal} along {np.round(info['u'], 2)}{pushed}")
    off = p["off"]
    u3 = np.array([*info["u"], 0.0])
    st, rl = p["stage"], p["release"]
    org = ex.obj_pos(name)
    z_way = _way_height(ex, name, org, st, R, off, st[2])
    for tgt, tol, n, v in (([*org[:2], z_way], 0.01, 80, cfg.v_max), ([*st[:2], z_way], 0.01, 200, cfg.v_max),
                           (st, 0.006, 80, None), (rl, 0.005, 150, None)):
        yield from _servo_object(ex, name, tgt, R, CLOSE, tol=tol, max_steps=n, v_max=v)
        if not ex.holding(name):
            ex.log.append(f"dropped {name} on the way in")
            return True
    # down onto the floor, let go, fingers back out along their length
    org = ex.obj_pos(name)
    bottom = float(ex.cloud(ex.body_id(name))[:, 2].min())
    yield from _servo_object(ex, name, org - [0, 0, bottom - p["floor"] - cfg.side_floor_gap], R, CLOSE, tol=0.003,
                             max_steps=40)
    yield from ex.hold(cfg.release_steps, OPEN, R)
    yield from ex.move(ex.eef_pos() - R[:, 2] * 0.05, R, OPEN, tol=0.01, max_steps=40)
    if p["push"] is not None:
        R = p["R_push"]
        yield from push_home(ex, name, p, R, u3)
    # out of the opening and straight up until the fingertips (the hand's lowest point) clear
    # the container, the hand still pitched. The next skill turns it back down on its way:
    # turned here, low down, its long side sweeps into an open door beside the way, and high
    # up this far out the arm runs out of reach (the elbow straightens onto its limit).
    yield from ex.move(ex.eef_pos() - u3 * 0.06, R, ex.prev[6], tol=0.015, max_steps=40)
    top = float(dense(ex, info["own"])[:, 2].max()) + 0.025
    yield from ex.move(np.array([*ex.eef_pos()[:2], max(top, ex.eef_pos()[2] + 0.04)]), R, ex.prev[6],
                       tol=0.015, max_steps=60)
    return True


def push_home(ex, name, p, R, u3):
    """Closed fingertips behind the object's trailing face, low down; push it along u3 until
    its body origin is as deep as the goal."""
    cfg = ex.cfg
    yield from ex.move(ex.eef_pos() - u3 * 0.03, R, OPEN, tol=0.01, rot_tol=0.06, max_steps=60)  # turn, behind
    yield from ex.hold(8, CLOSE, R)
    s_goal = float(p["goal"] @ u3)
    lat = p["push"] - u3 * (p["push"] @ u3)  # the lane (fixed lateral, height) of the push
    back = float((p["goal"] - ex.obj_pos(name)) @ u3)  # how far short the object lies
    start = p["push"] - u3 * (back + 0.02)
    yield from ex.move(start + [0, 0, 0.03], R, CLOSE, tol=0.01, max_steps=60)
    yield from ex.move(start, R, CLOSE, tol=0.006, max_steps=60, v_max=cfg.v_fine)
    moved = []
    for _ in range(150):
        s_obj = float(ex.obj_pos(name) @ u3)
        if s_obj >= s_goal - 0.002:
            break
        e = ex.eef_pos()
        moved.append(s_obj)
        if len(moved) > 40 and s_obj - moved.pop(0) < 0.002 and e @ u3 > float(p["push"] @ u3) - 0.002:
            break  # no further (against the back, or the fingers past the face)
        ahead = min(float(e @ u3) + 0.02, float(p["push"] @ u3) + 0.005)
        yield ex.action(lat + u3 * ahead, R, CLOSE, cfg.v_fine)
    yield from ex.move(ex.eef_pos() - u3 * 0.02, R, CLOSE, tol=0.008, max_steps=20)
