"""Top-down place: where on / in a region the object goes (clear of what is already there,
its footprint turned to fit a narrow opening), the floor it comes to rest on, and the
carry-lower-release-retreat motion (`put_down`)."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN
from srwm.labeling.sources.expert.control import rotz, wrap
from srwm.labeling.sources.expert.skills import lay_down
from srwm.labeling.taskspec import GoalLeaf


def place_target(ex, name: str, leaf_goal: str, predicate: str):
    """(goal xy, floor z under the object, container box or None). The goal xy is for the
    body origin (what LIBERO tests), or for the footprint centre when going into a box."""
    model, data = geo.raw(ex.sim)
    box = None
    if leaf_goal in ex.inner.object_sites_dict:
        site = ex.inner.object_sites_dict[leaf_goal]
        sid = model.site(site.name).id
        xy = np.array(data.site_xpos[sid][:2])
        pts = ex.cloud(int(model.site_bodyid[sid]))
        if predicate == "in":
            box = ex.region_box(leaf_goal)
        # the footprint as it will be once `place` has turned it to fit the opening
        turn = place_yaw(ex, name, 0.0, box)
        floor = _floor(ex, name, xy, pts, box, turn)
        xy2 = free_spot(ex, name, leaf_goal, xy, floor, box, turn=turn)
        if np.linalg.norm(xy2 - xy) > 1e-6:
            xy, floor = xy2, _floor(ex, name, xy2, pts, box, turn)
    else:
        xy = ex.obj_pos(leaf_goal)[:2]
        floor = _floor(ex, name, xy, ex.cloud(ex.body_id(leaf_goal)), None)
    return xy, floor, box


def _floor(ex, name, xy, pts, box, turn: float = 0.0) -> float:
    """Height the object's bottom rests at when placed at xy on / in the receptacle (into a
    box: with the footprint turned by `turn`, as `free_spot` placed it)."""
    sh = ex.shape(name)
    radius = 0.5 * max(sh.length, sh.width)
    ztop = box[4] if box is not None else None
    near = pts[np.linalg.norm(pts[:, :2] - xy, axis=1) < radius]
    if ztop is not None:
        near = near[near[:, 2] < ztop]
    floor = float(near[:, 2].max()) if len(near) else None
    # the supporting surface itself, by rays over the object's footprint at the goal: into a
    # box over the footprint's own (shrunk) outline, which a circle would stretch onto the
    # walls of a narrow compartment
    if box is not None:
        foot = (ex.cloud(ex.body_id(name))[:, :2] - sh.center) @ rotz(turn)[:2, :2].T
        ring = [xy] + list(xy + 0.7 * foot[:: max(1, len(foot) // 12)])
    else:
        ring = [xy] + [xy + 0.5 * radius * np.array([np.cos(a), np.sin(a)])
                       for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    z_from = ztop if ztop is not None else float(pts[:, 2].max()) + 0.05
    hit = ex.surface_z(ring, z_from, skip=(name,))
    if hit is not None:
        floor = hit if floor is None or ztop is not None else max(floor, hit)
    if floor is None:
        floor = box[3] if box is not None else float(pts[:, 2].max())
    return floor


def free_spot(ex, name: str, leaf_goal: str, xy: np.ndarray, floor: float, box,
              margin: float = 0.01, turn: float = 0.0) -> np.ndarray:
    """Where in a site region to put the object so that its footprint keeps clear of the
    objects already there (a second pot on a cook region) and, going into a box, of
    everything standing above its floor (walls, a cabinet frame over a half-open drawer);
    the centre when that is free. `turn` (rad about z) is how far the object will have been
    turned by then."""
    c, _, half, _, _ = ex.region_box(leaf_goal)
    names = [n for n in ex.inner.objects_dict if n != name]
    if box is not None:
        names += [n for n in ex.inner.fixtures_dict if "table" not in n and n != "floor"]
    clouds = [ex.cloud(ex.body_id(n)) for n in names]
    other = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if box is not None:
        other = other[other[:, 2] > floor + 0.008]
    other = other[:, :2]
    ref = ex.shape(name).center if box is not None else ex.obj_pos(name)[:2]
    foot = (ex.cloud(ex.body_id(name))[:, :2] - ref) @ rotz(turn)[:2, :2].T
    r = float(np.linalg.norm(foot, axis=1).max()) + margin
    other = other[np.linalg.norm(other - xy, axis=1) < r + float(np.linalg.norm(half)) + 0.02]
    foot = foot[:: max(1, len(foot) // 150)]

    def clash(q):
        if len(other) == 0:
            return 0
        d = np.linalg.norm((q + foot)[:, None, :] - other[None], axis=2)
        return int((d.min(1) < margin).sum())

    if box is not None:
        # into an opening: the whole footprint inside the box (where it fits), not just its centre
        lo, hi = c[:2] - half - foot.min(0) + 0.004, c[:2] + half - foot.max(0) - 0.004
        mid = c[:2] - (foot.min(0) + foot.max(0)) / 2
        lo, hi = np.where(lo <= hi, lo, mid), np.where(lo <= hi, hi, mid)
        xy = np.clip(xy, lo, hi)
    else:  # onto a region: the body origin inside it
        lo, hi = c[:2] - np.maximum(half - 0.01, 0.0), c[:2] + np.maximum(half - 0.01, 0.0)
    if clash(xy) == 0:
        return xy
    best = None
    for qx in np.arange(lo[0], hi[0] + 1e-9, 0.01):
        for qy in np.arange(lo[1], hi[1] + 1e-9, 0.01):
            q = np.array([qx, qy])
            cost = clash(q) + float(np.linalg.norm(q - xy))
            if best is None or cost < best[0]:
                best = (cost, q)
    return best[1]


def place_yaw(ex, name: str, yaw: float, box) -> float:
    """Turn the carried object so its long side lies along the container's long side
    when the opening is too narrow for it otherwise."""
    if box is None:
        return yaw
    sh = ex.shape(name)
    _, axes, half, _, _ = box
    if sh.length / 2 < min(half) - 0.005:
        return yaw
    long_box = axes[int(np.argmax(half))]
    cur = np.arctan2(sh.long_axis[1], sh.long_axis[0])
    want = np.arctan2(long_box[1], long_box[0])
    return yaw + wrap(2 * (want - cur)) / 2


def put_down(ex, name: str, xy, floor: float, box=None):
    """Carry the held object over xy, lower it until its bottom is at `floor`, release, retreat.
    xy is for the body origin, or with a container `box` for the footprint centre."""
    cfg = ex.cfg
    yaw = place_yaw(ex, name, ex.current_yaw(), box)
    # the point brought over the goal: the body origin (what LIBERO tests), or for a
    # container opening the footprint centre (what has to fit through it)
    ref = (lambda: ex.shape(name).center) if box is not None else (lambda: ex.obj_pos(name)[:2])
    eef = ex.eef_pos()
    off = ref() - eef[:2]  # held fixed while carried
    below = eef[2] - float(ex.cloud(ex.body_id(name))[:, 2].min())
    goal_eef_xy = xy - off
    z_cruise = max(ex.cruise_z(eef, goal_eef_xy, exclude=(name,)) + below, floor + below + 0.06)
    z_cruise = max(z_cruise, eef[2])
    yield from ex.move([*eef[:2], z_cruise], yaw, CLOSE, tol=0.015, max_steps=80)
    yield from ex.move([*goal_eef_xy, z_cruise], yaw, CLOSE, tol=0.01, max_steps=200)
    # align: correct for the carried object's swing (and turn), then lower
    for _ in range(3):
        goal_eef_xy = xy - (ref() - ex.eef_pos()[:2])
        yield from ex.move([*goal_eef_xy, z_cruise], yaw, CLOSE, tol=0.006, max_steps=40,
                             v_max=cfg.v_fine)
    z_release = floor + below + 0.012
    yield from ex.move([*goal_eef_xy, z_release], yaw, CLOSE, tol=0.006, max_steps=120,
                         v_max=cfg.v_fine)
    yield from ex.hold(cfg.release_steps, OPEN, yaw)
    up = ex.eef_pos() + [0, 0, 0.08]
    yield from ex.move(up, yaw, OPEN, tol=0.015, max_steps=40)


def place(ex, name: str, leaf: GoalLeaf):
    if lay_down.lying_place(ex, ex.current) is not None:
        yield from lay_down.lay_down(ex, name, leaf)
        return
    xy, floor, box = place_target(ex, name, leaf.goal, leaf.predicate)
    yield from put_down(ex, name, xy, floor, box)


