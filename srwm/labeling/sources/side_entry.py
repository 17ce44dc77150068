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

Functions take the `Expert` instance; the skills are generators of actions like its own.
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert import CLOSE, GRIPPER_MAX_OPENING, OPEN, _rot

Z = np.array([0.0, 0.0, 1.0])
TILTS = (np.radians(45), np.radians(60), np.radians(30))  # hand pitch from vertical, preferred first
PUSH_TILTS = (np.radians(60), np.radians(75))  # pushing: fingertips ahead, the hand well behind
VOX = 0.005


def _own_bodies(ex, goal: str) -> set[int]:
    model, _ = geo.raw(ex.sim)
    sid = model.site(ex.inner.object_sites_dict[goal].name).id
    return set(geo.subtree(model, int(model.site_bodyid[sid])))


def _ray(ex, start, direction, bodies: set[int], max_dist: float) -> float | None:
    """Distance along a ray to the first collision geom of `bodies` (looking through all
    else), or None within max_dist."""
    import mujoco

    model, data = geo.raw(ex.sim)
    gid = np.zeros(1, np.int32)
    p = np.asarray(start, dtype=float).copy()
    d = np.asarray(direction, dtype=float)
    gone = 0.0
    for _ in range(16):
        dist = mujoco.mj_ray(model, data, p, d, None, 1, -1, gid)
        if dist < 0 or gone + dist > max_dist:
            return None
        g = int(gid[0])
        gone += dist
        if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g]):
            return gone
        p = p + d * (dist + 1e-4)
        gone += 1e-4
    return None


def entry_side(ex, goal: str):
    """How to get into region `goal` when its container closes it from above, else None.

    Returns dict(u: (2,) horizontal entry direction (into the container), floor, ceil: z of
    the container's floor and ceiling over the region centre, own: the container's bodies).
    Closed above: a ray up from the region centre meets the container's own body (its site
    body's subtree, so a drawer under a cabinet frame is not). Open side: of the container
    frame's four horizontal axes, the ones along which rays from the region run out without
    meeting it; the one facing the robot where several do.
    """
    if goal not in ex.inner.object_sites_dict:
        return None
    model, data = geo.raw(ex.sim)
    c = ex.region_box(goal)[0]
    own = _own_bodies(ex, goal)
    up = _ray(ex, c, Z, own, 0.3)
    down = _ray(ex, c, -Z, own, 0.3)
    if up is None or down is None:
        return None
    ceil, floor = float(c[2] + up), float(c[2] - down)
    mid = np.array([*c[:2], 0.5 * (floor + ceil)])
    sid = model.site(ex.inner.object_sites_dict[goal].name).id
    M = data.xmat[int(model.site_bodyid[sid])].reshape(3, 3)
    base = np.array(ex.sim.data.get_body_xpos(ex.robot.robot_model.root_body))
    best = None
    for k in range(2):
        ax = M[:, k] - Z * (M[:, k] @ Z)
        if np.linalg.norm(ax) < 0.5:
            continue
        ax /= np.linalg.norm(ax)
        for e in (ax, -ax):
            side = np.array([-e[1], e[0], 0.0])
            if all(_ray(ex, mid + side * o, e, own, 0.5) is None for o in (-0.02, 0.0, 0.02)):
                facing = float(e[:2] @ (base[:2] - c[:2]))
                if best is None or facing > best[0]:
                    best = (facing, e)
    if best is None:
        return None
    return dict(u=-best[1][:2], floor=floor, ceil=ceil, own=own)


# ----------------------------------------------------------------- geometry helpers
class _Occ:
    """Occupancy of a point set on a voxel grid, grown by `grow` (a cube), for fast
    clearance look-ups of many candidate poses."""

    def __init__(self, pts, lo, hi, grow=0.01, vox=VOX):
        self.lo, self.vox = np.asarray(lo, float), vox
        self.n = np.ceil((np.asarray(hi) - self.lo) / vox).astype(int) + 1
        g = np.zeros(self.n, bool)
        if len(pts):
            i = np.floor((pts - self.lo) / vox).astype(int)
            ok = np.all((i >= 0) & (i < self.n), axis=1)
            g[tuple(i[ok].T)] = True
        k = int(round(grow / vox))
        for ax in range(3):
            h = g.copy()
            for s in range(1, k + 1):
                h[(slice(None),) * ax + (slice(s, None),)] |= g[(slice(None),) * ax + (slice(None, -s),)]
                h[(slice(None),) * ax + (slice(None, -s),)] |= g[(slice(None),) * ax + (slice(s, None),)]
            g = h
        self.g = g

    def hits(self, q) -> int:
        return int(self.where(q).sum())

    def where(self, q) -> np.ndarray:
        """Occupied flags of points q (..., 3)."""
        i = np.floor((np.asarray(q) - self.lo) / self.vox).astype(int)
        ok = np.all((i >= 0) & (i < self.n), axis=-1)
        out = np.zeros(ok.shape, bool)
        out[ok] = self.g[tuple(i[ok].T)]
        return out


class _Scene:
    """The container (dense points, a tight margin) and the rest of the scene (the expert's
    clouds, a wider one) as one look-up."""

    def __init__(self, *occs):
        self.occs = occs

    def hits(self, q) -> int:
        return sum(o.hits(q) for o in self.occs)

    def where(self, q) -> np.ndarray:
        return np.logical_or.reduce([o.where(q) for o in self.occs])


def _scene_occ(ex, name, own, lo, hi):
    """Everything but the carried object and the robot, within lo..hi."""
    rest = ex.obstacle_points(exclude=(name, *[n for n in ex.inner.fixtures_dict if ex.body_id(n) in own]))
    rest = rest[np.all((rest >= lo) & (rest <= hi), axis=1)]
    return _Scene(_Occ(_dense(ex, own), lo, hi, grow=0.005, vox=VOX / 2), _Occ(rest, lo, hi, grow=0.01))


def _thin(p: np.ndarray, n: int) -> np.ndarray:
    return p[:: max(1, len(p) // n)]


def hand_local(ex) -> np.ndarray:
    """Collision points of the hand, fingers and last link in the eef frame (cached)."""
    if getattr(ex, "_side_hand", None) is None:
        model, _ = geo.raw(ex.sim)
        R, p = ex.eef_mat(), ex.eef_pos()
        out = []
        for b in range(model.nbody):
            nm = model.body(b).name
            if nm.startswith("gripper0_") or nm in ("robot0_right_hand", "robot0_link7"):
                w = geo.BodyCloud(ex.sim, b, bodies=[b]).world(ex.sim)
                if len(w):
                    out.append((w - p) @ R)
        ex._side_hand = _thin(np.concatenate(out), 1500)
    return ex._side_hand


def _dense(ex, bodies, step: float = 0.004) -> np.ndarray:
    """Collision surface points of `bodies` in world coordinates, box faces on a grid `step`
    apart (the expert's own clouds space them 1.5 cm, too coarse for a tight fit)."""
    import mujoco

    model, data = geo.raw(ex.sim)
    out = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) not in bodies or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX):
            h = model.geom_size[g]
            ax = [np.linspace(-h[i], h[i], int(np.ceil(2 * h[i] / step)) + 1) for i in range(3)]
            pts = []
            for i in range(3):
                j, k = [x for x in range(3) if x != i]
                A, B = np.meshgrid(ax[j], ax[k], indexing="ij")
                for sgn in (-1, 1):
                    f = np.zeros((A.size, 3))
                    f[:, i], f[:, j], f[:, k] = sgn * h[i], A.ravel(), B.ravel()
                    pts.append(f)
            pts = np.concatenate(pts)
        else:
            pts = geo._geom_local_points(model, g)
            if pts is None:
                continue
        out.append(pts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.concatenate(out) if out else np.zeros((0, 3))


def _closed_part_points(ex, goal: str) -> np.ndarray:
    """The container's articulated part (a door) as it will be once shut; empty if none."""
    import mujoco

    ent = ex.articulated_entity(goal)
    if ent is None:
        return np.zeros((0, 3))
    jname, fobj = ex.articulation(ent)
    q = geo.joint_qpos(ex.sim, jname)
    qc = ex.q_goal(fobj, "closed", q)
    pts = _dense(ex, {geo.joint_body(ex.sim, jname)})
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    model, _ = geo.raw(ex.sim)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
    if int(model.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
        return pts + axis * (qc - q)
    return (pts - anchor) @ _rot(axis, qc - q).T + anchor


def _hand_frame(ex, u, tilt) -> np.ndarray:
    """eef orientation pitched `tilt` from vertical toward u (fingers in and down), the
    fingers closing across u (so the hand's long side lies along the opening)."""
    a = np.array([*(u * np.sin(tilt)), -np.cos(tilt)])
    return ex.frame_for_near(a, np.array([-u[1], u[0], 0.0]))


def trailing_grasps(ex, name: str, u: np.ndarray) -> list[np.ndarray]:
    """Pinch points on the part of the object farthest back along u (fingers closing across
    u): a section that fits between the fingers, with nothing else of the object where the
    open fingers come down; near its top, and lower down (which keeps the hand lower, under
    a low ceiling). Empty when the trailing part is too wide."""
    pts = ex.cloud(ex.body_id(name))
    c = np.array([-u[1], u[0]])
    s, l = pts[:, :2] @ u, pts[:, :2] @ c
    band = s < float(s.min()) + 0.018
    ztop, zlo = float(pts[band, 2].max()), float(pts[band, 2].min())
    out = []
    for zg in sorted({round(max(ztop - 0.022, zlo + 0.012), 3), round(max(0.5 * (ztop + zlo), zlo + 0.015), 3)},
                     reverse=True):
        sec = band & (pts[:, 2] > zg - 0.012) & (pts[:, 2] < zg + 0.012)
        if sec.sum() < 2:
            continue
        lw = l[sec]
        if lw.max() - lw.min() > GRIPPER_MAX_OPENING - 0.02:
            continue
        lc = 0.5 * float(lw.max() + lw.min())
        sc = 0.5 * float(s[sec].min() + s[sec].max())
        # the open fingers' path down: beside the section, level with and above it
        side = (np.abs(l - lc) > 0.5 * (lw.max() - lw.min()) + 0.006) & (np.abs(l - lc) < 0.055)
        if (side & (np.abs(s - sc) < 0.014) & (pts[:, 2] > zg - 0.02)).any():
            continue
        out.append(np.array([*(u * sc + c * lc), zg]))
    return out


def _grasp_clear(ex, name, q, R, support_z) -> bool:
    """The pitched hand, at the pinch and on its way down to it, clear of everything but the
    object and above the surface the object stands on."""
    hand = hand_local(ex) @ R.T
    lo, hi = q - 0.3, q + 0.3
    obst = ex.obstacle_points(exclude=(name,))
    obst = obst[np.all((obst >= lo) & (obst <= hi), axis=1)]
    occ = _Occ(obst, lo, hi, grow=0.008)
    return all(occ.hits(hand + p) == 0 and float((hand + p)[:, 2].min()) > support_z + 0.005
               for p in (q, q - R[:, 2] * 0.07))


def _fingertip(ex, R, u3) -> np.ndarray:
    """Offset from the eef of the closed fingertips' leading edge along u3 (what pushes): its
    lead along u3 and its height, centred between the fingers."""
    h = hand_local(ex)
    w = h[(np.abs(h[:, 0]) < 0.07) & (h[:, 2] > -0.015)] @ R.T
    k = int(np.argmax(w @ u3))
    return u3 * float(w[k] @ u3) + Z * float(w[k, 2])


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
    u = np.asarray(info["u"], float)
    u3 = np.array([*u, 0.0])
    floor, ceil = info["floor"], info["ceil"]
    c = np.array([-u[1], u[0]])
    org = ex.obj_pos(name)
    rel = ex.cloud(ex.body_id(name)) - org
    b_rel, t_rel = float(rel[:, 2].min()), float(rel[:, 2].max())
    room = ceil - floor - (t_rel - b_rel)
    if room < 0.01:
        return None
    e = float(np.clip(0.35 * room, 0.006, 0.02))  # entry: bottom this far over the floor
    cands = []
    if off is None:
        for q in trailing_grasps(ex, name, u):
            for tilt in TILTS:
                Rh = _hand_frame(ex, u, tilt)
                if _grasp_clear(ex, name, q, Rh, org[2] + b_rel):
                    cands.append((q, Rh, q - org))
    else:
        cands.append((org + off, R, off))
    cen, _, half, _, _ = ex.region_box(goal)
    lo = np.array([*(cen[:2] - half - 0.25), floor - 0.05])
    hi = np.array([*(cen[:2] + half + 0.25), ceil + 0.2])
    occ = _scene_occ(ex, name, info["own"], lo, hi)
    occ_door = _Occ(_closed_part_points(ex, goal), lo, hi, grow=0.005, vox=VOX / 2)
    body = _thin(rel[rel[:, 2] > b_rel + 0.012], 300)  # what must clear walls and ceiling
    foot = _thin(rel, 300)
    hand = hand_local(ex)
    own_pts = _dense(ex, info["own"])
    # the trailing face, low down: where the fingertips push
    s_rel = rel[:, :2] @ u
    zp = b_rel + min(0.035, 0.4 * (t_rel - b_rel))
    face = rel[(np.abs(rel[:, 2] - zp) < 0.012) & (s_rel < s_rel.min() + 0.03)]
    contact = None if len(face) == 0 else np.array(
        [*(u * float((face[:, :2] @ u).min()) + c * float(np.median(face[:, :2] @ c))), zp])
    # the grid: lanes across the opening, depths from short of the region to its back
    corners = cen[:2] + half * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    ss = np.arange((corners @ u).min() - 0.08, (corners @ u).max() + 1e-9, VOX)
    ls = np.arange((corners @ c).min(), (corners @ c).max() + 1e-9, VOX)
    S, L = np.meshgrid(ss, ls, indexing="ij")  # (ns, nl)
    oz = floor + e - b_rel  # origin z while entering
    cells = np.stack([*(S[..., None] * u + L[..., None] * c).transpose(2, 0, 1), np.full(S.shape, oz)], -1)
    flat = cells.reshape(-1, 3)
    inside = np.all(np.abs(flat[:, :2] - cen[:2]) < half - 0.012, axis=1).reshape(S.shape)
    body_ok = ~occ.where(flat[:, None] + body[None]).any(1).reshape(S.shape)
    door_ok = ~occ_door.where(flat[:, None] + (foot + [0, 0, -e + 0.004])[None]).any(1).reshape(S.shape)
    final = inside & body_ok & door_ok
    if not final.any():
        return None
    bad = flat[~final.ravel()][:, :2]
    good = flat[final.ravel()][:, :2]
    depth = np.full(S.shape, -1.0)
    depth[final] = np.linalg.norm(good[:, None] - bad[None], axis=2).min(1) if len(bad) else 1.0
    score = np.where(final, np.minimum(depth, 0.02) - 0.1 * np.linalg.norm(cells[..., :2] - cen[:2], axis=-1), -np.inf)
    push_frames = [_hand_frame(ex, u, t) for t in PUSH_TILTS]
    best = None
    for q, Rh, of in cands:
        H_w = hand @ Rh.T + of  # hand points relative to the body origin
        rel_ok = body_ok.copy()
        rel_ok[rel_ok] = ~occ.where(cells[rel_ok][:, None] + H_w[None]).any(1)
        for k in np.argsort(-score, axis=None)[:40]:
            i, j = np.unravel_index(k, S.shape)
            if not final[i, j]:
                break
            # release: the deepest clear point of the lane within 6 cm short of the goal
            r = i
            while r >= 0 and i - r <= 12 and not rel_ok[r, j] and body_ok[r, j]:
                r -= 1
            if r < 0 or not rel_ok[r, j] or not body_ok[r:i + 1, j].all():
                continue
            o, orl = cells[i, j], cells[r, j]
            sc = float(score[i, j]) - 0.05 * (i - r) * VOX
            push = Rp = None
            if r < i:
                if contact is None:
                    continue
                # the fingertips on the trailing face with the object home, the hand clear there
                # and where the push starts; the steeper pitch keeps the wrist up (off an open
                # door beside the way), the flatter one the hand farther back
                for n_p, Rp in enumerate(push_frames):
                    push = o + contact - [0, 0, e - 0.004] - _fingertip(ex, Rp, u3)
                    if not (occ.hits(hand @ Rp.T + push) or occ.hits(hand @ Rp.T + push - u3 * ((o - orl) @ u3))):
                        sc -= 0.004 * n_p
                        break
                else:
                    continue
            if best is not None and sc <= best[0] + 1e-3:  # ties: the earlier (higher, less pitched)
                continue
            st = _stage(orl, u, foot, own_pts, c)
            # the straight way in: object and hand clear at every few cm
            n = int(np.ceil(np.linalg.norm(orl[:2] - st[:2]) / 0.02)) + 1
            if all(occ.hits(body + p) == 0 and occ.hits(H_w + p) == 0 for p in np.linspace(st, orl, n)):
                best = (sc, dict(q=q, R=Rh, off=of, goal=o, release=orl, stage=st, push=push,
                                 R_push=Rp, floor=floor))
    return None if best is None else best[1]


def _stage(o, u, foot, own_pts, c):
    """Origin in front of the opening from where the object goes straight in to o: its leading
    side 3 cm short of the container's front (the container's nearest point in its lane)."""
    s_obj = foot[:, :2] @ u
    l_obj = foot[:, :2] @ c
    lane = own_pts[(own_pts[:, :2] @ c > o[:2] @ c + l_obj.min() - 0.01)
                   & (own_pts[:, :2] @ c < o[:2] @ c + l_obj.max() + 0.01)]
    s_front = float((lane[:, :2] @ u).min()) if len(lane) else o[:2] @ u
    back = max(0.0, o[:2] @ u + s_obj.max() - (s_front - 0.03))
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
        yield ex._action(p + err, R, grip, v_max)
    return False


def _way_height(ex, name, p_from, p_to, R, off, z_min):
    """Lowest origin z (from z_min up) at which object and hand clear the scene along the
    straight way p_from -> p_to (origins, xy)."""
    rel = ex.cloud(ex.body_id(name)) - ex.obj_pos(name)
    body = _thin(rel, 200)
    H_w = hand_local(ex) @ R.T + off
    lo = np.minimum(p_from, p_to) - 0.3
    hi = np.maximum(p_from, p_to) + 0.3
    lo[2], hi[2] = z_min - 0.2, z_min + 0.6
    obst = ex.obstacle_points(exclude=(name,))
    obst = obst[np.all((obst >= lo) & (obst <= hi), axis=1)]
    occ = _Occ(obst, lo, hi, grow=0.012)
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
    pre = q - a * 0.07
    eef = ex.eef_pos()
    z_cruise = max(ex.cruise_z(eef, pre), pre[2] + 0.04)
    if ex._prev[6] > 0 or ex._gripper_opening() < 0.06:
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
    yield from _servo_object(ex, name, org - [0, 0, bottom - p["floor"] - 0.004], R, CLOSE, tol=0.003,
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
    yield from ex.move(ex.eef_pos() - u3 * 0.06, R, ex._prev[6], tol=0.015, max_steps=40)
    top = float(_dense(ex, info["own"])[:, 2].max()) + 0.025
    yield from ex.move(np.array([*ex.eef_pos()[:2], max(top, ex.eef_pos()[2] + 0.04)]), R, ex._prev[6],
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
        yield ex._action(lat + u3 * ahead, R, CLOSE, cfg.v_fine)
    yield from ex.move(ex.eef_pos() - u3 * 0.02, R, CLOSE, tol=0.008, max_steps=20)
