"""Side entry geometry: is a region closed from above and where is its open side
(`entry_side`), voxel occupancy for fast clearance tests, dense collision points, the hand's
own points, and the pinch points on an object's trailing part. See `side_entry`."""


from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import GRIPPER_MAX_OPENING
from srwm.labeling.sources.expert.control import rot

Z = np.array([0.0, 0.0, 1.0])  # the tuned tilts, voxel and margins are `ExpertConfig.side_*` fields


def own_bodies(ex, goal: str) -> set[int]:
    model, _ = geo.raw(ex.sim)
    sid = model.site(ex.inner.object_sites_dict[goal].name).id
    return set(geo.subtree(model, int(model.site_bodyid[sid])))


def ray(ex, start, direction, bodies: set[int], max_dist: float) -> float | None:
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
    c = ex.region_box(goal)[0]
    own = own_bodies(ex, goal)
    up = ray(ex, c, Z, own, 0.3)
    down = ray(ex, c, -Z, own, 0.3)
    if up is None or down is None:
        return None
    ceil, floor = float(c[2] + up), float(c[2] - down)
    mid = np.array([*c[:2], 0.5 * (floor + ceil)])
    base = np.array(ex.sim.data.get_body_xpos(ex.robot.robot_model.root_body))
    e = open_side(ex, goal, mid, own, base[:2])
    if e is None:
        return None
    return dict(u=-e[:2], floor=floor, ceil=ceil, own=own)


def open_side(ex, goal: str, mid, own: set[int], base_xy):
    """The way out of region `goal`'s layer (3,): of its container frame's horizontal axes, one along
    which rays from `mid` (3,) meet nothing of the container `own`; the one facing the robot base
    `base_xy` (2,) where several do. None when the layer is closed all round."""
    model, data = geo.raw(ex.sim)
    sid = model.site(ex.inner.object_sites_dict[goal].name).id
    M = data.xmat[int(model.site_bodyid[sid])].reshape(3, 3)
    best = None
    for k in range(2):
        ax = M[:, k] - Z * (M[:, k] @ Z)
        if np.linalg.norm(ax) < 0.5:
            continue
        ax /= np.linalg.norm(ax)
        for e in (ax, -ax):
            side = np.array([-e[1], e[0], 0.0])
            if all(ray(ex, mid + side * o, e, own, 0.5) is None for o in (-0.02, 0.0, 0.02)):
                facing = float(e[:2] @ (base_xy - mid[:2]))
                if best is None or facing > best[0]:
                    best = (facing, e)
    return None if best is None else best[1]


# ----------------------------------------------------------------- geometry helpers
class Occ:
    """Occupancy of a point set on a voxel grid, grown by `grow` (a cube), for fast
    clearance look-ups of many candidate poses."""

    def __init__(self, pts, lo, hi, grow: float, vox: float):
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


class SceneOcc:
    """The container (dense points, a tight margin) and the rest of the scene (the expert's
    clouds, a wider one) as one look-up."""

    def __init__(self, *occs):
        self.occs = occs

    def hits(self, q) -> int:
        return sum(o.hits(q) for o in self.occs)

    def where(self, q) -> np.ndarray:
        return np.logical_or.reduce([o.where(q) for o in self.occs])


def scene_occ(ex, name, own, lo, hi):
    """Everything but the carried object and the robot, within lo..hi."""
    rest = ex.obstacle_points(exclude=(name, *[n for n in ex.inner.fixtures_dict if ex.body_id(n) in own]))
    rest = rest[np.all((rest >= lo) & (rest <= hi), axis=1)]
    cfg = ex.cfg
    return SceneOcc(Occ(dense(ex, own), lo, hi, grow=cfg.side_container_grow, vox=cfg.side_voxel / 2),
                    Occ(rest, lo, hi, grow=cfg.side_scene_grow, vox=cfg.side_voxel))


def thin(p: np.ndarray, n: int) -> np.ndarray:
    return p[:: max(1, len(p) // n)]


def hand_local(ex) -> np.ndarray:
    """Collision points of the hand, fingers and last link in the eef frame (cached)."""
    if "side_hand" not in ex.clouds:
        model, _ = geo.raw(ex.sim)
        R, p = ex.eef_mat(), ex.eef_pos()
        out = []
        for b in range(model.nbody):
            nm = model.body(b).name
            if nm.startswith("gripper0_") or nm in ("robot0_right_hand", "robot0_link7"):
                w = geo.BodyCloud(ex.sim, b, bodies=[b]).world(ex.sim)
                if len(w):
                    out.append((w - p) @ R)
        ex.clouds["side_hand"] = thin(np.concatenate(out), 1500)
    return ex.clouds["side_hand"]


def dense(ex, bodies, step: float = 0.004) -> np.ndarray:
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
            pts = geo.geom_local_points(model, g)
            if pts is None:
                continue
        out.append(pts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.concatenate(out) if out else np.zeros((0, 3))


def closed_part_points(ex, goal: str) -> np.ndarray:
    """The container's articulated part (a door) as it will be once shut; empty if none."""
    import mujoco

    ent = ex.articulated_entity(goal)
    if ent is None:
        return np.zeros((0, 3))
    jname, fobj = ex.articulation(ent)
    q = geo.joint_qpos(ex.sim, jname)
    qc = ex.q_goal(fobj, "closed", q)
    pts = dense(ex, {geo.joint_body(ex.sim, jname)})
    anchor, axis = geo.joint_axis_world(ex.sim, jname)
    model, _ = geo.raw(ex.sim)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
    if int(model.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
        return pts + axis * (qc - q)
    return (pts - anchor) @ rot(axis, qc - q).T + anchor


def hand_frame(ex, u, tilt) -> np.ndarray:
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


def grasp_clear(ex, name, q, R, support_z) -> bool:
    """The pitched hand, at the pinch and on its way down to it, clear of everything but the
    object and above the surface the object stands on."""
    cfg = ex.cfg
    hand = hand_local(ex) @ R.T
    lo, hi = q - 0.3, q + 0.3
    obst = ex.obstacle_points(exclude=(name,))
    obst = obst[np.all((obst >= lo) & (obst <= hi), axis=1)]
    occ = Occ(obst, lo, hi, grow=cfg.side_grasp_grow, vox=cfg.side_voxel)
    return all(occ.hits(hand + p) == 0 and float((hand + p)[:, 2].min()) > support_z + 0.005
               for p in (q, q - R[:, 2] * cfg.side_grasp_standoff))


def fingertip(ex, R, u3) -> np.ndarray:
    """Offset from the eef of the closed fingertips' leading edge along u3 (what pushes): its
    lead along u3 and its height, centred between the fingers."""
    h = hand_local(ex)
    w = h[(np.abs(h[:, 0]) < 0.07) & (h[:, 2] > -0.015)] @ R.T
    k = int(np.argmax(w @ u3))
    return u3 * float(w[k] @ u3) + Z * float(w[k, 2])


