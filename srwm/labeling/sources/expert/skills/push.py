"""Push a flat wide object (a plate) over the table into a table zone, along a grid route
clear of the rest of the scene; where an object alone bars every route (a box beside the
zone), it is first set down out of the way (`clear_way`)."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources.expert.config import CLOSE, GRIPPER_MAX_OPENING, OPEN
from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.sources.expert.skills import drawer, grasp, place
from srwm.labeling.taskspec import GoalLeaf


def pushable(ex, name: str, goal: str) -> bool:
    """Too wide to grasp across, too flat to pinch, and bound for a table zone: push it."""
    region = ex.spec.regions.get(goal)
    sh = ex.shape(name)
    return (region is not None and region.kind == "table_zone"
            and sh.width > GRIPPER_MAX_OPENING - ex.cfg.grasp_width_margin and sh.height < ex.cfg.push_max_height)


def push_start(ex, name: str, c, d, pts, hollow: bool):
    """Where the hand goes down to push the object from c along d: (xy, z, grip, how far
    behind the centre the fingers ride, closing axis), or None where the way down is blocked. An
    open-topped object (a plate) is pushed from inside: the closed fingers set down on its
    floor and ride against the inside of its leading rim, which holds it from sliding off
    sideways and needs no room behind it; anything else by the open fingers as a fork
    behind its trailing side."""
    sh = ex.shape(name)
    R = 0.5 * max(sh.length, sh.width)
    lat = np.array([-d[1], d[0]])
    if hollow:
        xy = np.array(c, dtype=float)
        floor = ex.surface_z([xy], sh.top + 0.05)
        z = max(sh.bottom, floor if floor is not None else sh.bottom) + 0.004
        now = (ex.eef_mat() @ ex.close_local)[:2]
        for closing in (now, lat, d + lat, d - lat, d):  # the post keeps its heading where free
            if np.linalg.norm(closing) > 0.3 and ex.gripper_hits(np.array([*xy, z]), closing, pts) == 0:
                return xy, z, CLOSE, -(R - 0.03), closing
    xy = c - d * (R + 0.04)
    if ex.gripper_hits(np.array([*xy, sh.bottom + 0.012]), lat, pts) == 0:
        return xy, sh.bottom + 0.012, OPEN, R + 0.005, lat
    return None


def push_route(ex, name: str, leaf_goal: str, step: float | None = None, ignore=()):
    """Straight legs (a list of xy waypoints) along which the object can be slid over the
    table into the region without running into anything (but the objects in `ignore`) on
    the way or at the end: a shortest grid path for its footprint circle, with turns
    penalised."""
    import heapq

    step = ex.cfg.push_grid if step is None else step

    sh = ex.shape(name)
    own = ex.cloud(ex.body_id(name))
    off = sh.center - ex.obj_pos(name)[:2]  # footprint centre from the body origin
    r = float(np.linalg.norm(own[:, :2] - sh.center, axis=1).max()) + 0.003
    pts = ex.obstacle_points(exclude=(name, *ignore))
    low = pts[pts[:, 2] < sh.top + 0.01][:, :2]
    bc, _, half, _, _ = ex.region_box(leaf_goal)
    c0 = ex.obj_pos(name)[:2]
    lo = np.minimum(c0, bc[:2] - half) - 0.12
    lo = bc[:2] - step * np.ceil((bc[:2] - lo) / step)  # the grid through the region's centre
    n = np.ceil((np.maximum(c0, bc[:2] + half) + 0.12 - lo) / step).astype(int) + 1
    gx, gy = np.meshgrid(np.arange(n[0]), np.arange(n[1]), indexing="ij")
    xy = lo + step * np.stack([gx, gy], -1)  # (nx, ny, 2) body origins
    if len(low):
        dmin = np.full(gx.shape, np.inf)
        for i in range(0, len(low), 512):
            q = low[i:i + 512]
            dd = np.linalg.norm((xy + off)[:, :, None, :] - q[None, None], axis=-1).min(-1)
            dmin = np.minimum(dmin, dd)
    else:
        dmin = np.full(gx.shape, np.inf)
    free = dmin > r
    roomy = dmin > r + 0.012  # preferred: room for the object to drift off the line
    inside = np.all(np.abs(xy - bc[:2]) < half - 0.006, axis=-1) & free
    if (inside & roomy).any():
        inside &= roomy
    if not inside.any():
        return None
    start = tuple(np.clip(np.round((c0 - lo) / step).astype(int), 0, n - 1))
    dirs = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]
    best = {}
    heap = [(0.0, start, -1)]
    prev = {}
    goal_state = None
    while heap:
        cost, cell, k = heapq.heappop(heap)
        if best.get((cell, k), np.inf) < cost:
            continue
        if inside[cell]:
            goal_state = (cell, k)
            break
        for j, (dx, dy) in enumerate(dirs):
            nb = (cell[0] + dx, cell[1] + dy)
            if not (0 <= nb[0] < n[0] and 0 <= nb[1] < n[1]) or not free[nb]:
                continue
            c2 = cost + step * np.hypot(dx, dy) * (1.0 if roomy[nb] else 4.0) + (0.03 if k not in (-1, j) else 0.0)
            if c2 < best.get((nb, j), np.inf):
                best[(nb, j)] = c2
                prev[(nb, j)] = (cell, k)
                heapq.heappush(heap, (c2, nb, j))
    if goal_state is None:
        return None
    path, st = [], goal_state
    while st[1] != -1:
        path.append(st)
        st = prev[st]
    path.reverse()
    way = [xy[path[i][0]] for i in range(len(path)) if i + 1 == len(path) or path[i + 1][1] != path[i][1]]
    return way or [xy[start]]  # already over a free spot of the region


def push(ex, name: str, leaf: GoalLeaf):
    """Slide the object over the table into the region, leg by leg along `push_route`, with
    the fingers behind it (see `push_start`)."""
    cfg = ex.cfg
    pts = ex.obstacle_points(exclude=(name,))
    hollow = ex.hollow(name)
    for _reapproach in range(cfg.push_reapproach):
        if ex.leaf_true(leaf):
            return
        route = push_route(ex, name, leaf.goal)
        if route is None:
            if not (yield from clear_way(ex, name, leaf.goal)):
                raise LeafFailed(f"no way to push {name} into {leaf.goal}")
            pts = ex.obstacle_points(exclude=(name,))
            continue
        c = ex.obj_pos(name)[:2]
        way = route[0]
        final = len(route) == 1
        if np.linalg.norm(way - c) < 0.01:
            if final:
                return
            way = route[1]
        d = (way - c) / np.linalg.norm(way - c)
        plan = push_start(ex, name, c, d, pts, hollow)
        if plan is None:
            raise LeafFailed(f"no free spot to push {name} from")
        xy, z, grip, back, closing = plan
        yaw = ex.yaw_for_closing(closing)
        if grip == CLOSE and ex.prev[6] < 0:
            yield from ex.hold(8, CLOSE)
        yield from ex.approach_from_above(np.array([*xy, z]), yaw, grip)
        moved = [ex.obj_pos(name)[:2]]
        for _ in range(cfg.push_steps):
            c = ex.obj_pos(name)[:2]
            err = way - c
            if np.linalg.norm(err) < 0.006:
                break
            moved.append(c)
            if len(moved) > 40 and np.linalg.norm(c - moved.pop(0)) < 0.003:
                break  # stuck: come round again
            d2 = err / np.linalg.norm(err)
            behind = c - d2 * back
            lateral = (ex.eef_pos()[:2] - behind) @ np.array([-d2[1], d2[0]])
            if abs(lateral) > 0.025:
                break  # lost the object: come round again
            # the closed post bears down on the floor as it goes, so as not to ride up the rim
            tgt = np.array([*(behind + d2 * min(0.03, np.linalg.norm(err) + 0.002)), z - (0.015 if grip == CLOSE else 0.0)])
            yield ex.action(tgt, yaw, grip, cfg.v_fine)
        yield from ex.move(ex.eef_pos() - [*(d * 0.03), -0.0], yaw, grip, tol=0.01, max_steps=20)
        yield from ex.move(ex.eef_pos() + [0, 0, 0.08], yaw, grip, tol=0.015, max_steps=40)


def clear_way(ex, name: str, leaf_goal: str):
    """No push route: the object (not a fixture) nearest the region without which a route
    exists is picked up and set down on a free table spot clear of that route by a hand's
    width (`drawer.room_spot`). True when one was moved; False (nothing done) when no single
    object bars the way."""
    bc = ex.region_box(leaf_goal)[0][:2]
    others = sorted((n for n in ex.inner.objects_dict if n != name),
                    key=lambda n: float(np.linalg.norm(ex.shape(n).center - bc)))
    own = ex.cloud(ex.body_id(name))
    own = own[:: max(1, len(own) // 200), :2] - ex.obj_pos(name)[:2]  # footprint about the origin
    for other in others:
        route = push_route(ex, name, leaf_goal, ignore=(other,))
        if route is None:
            continue
        way = [ex.obj_pos(name)[:2], *route]
        centres = [a + f * (b - a) for a, b in zip(way[:-1], way[1:])
                   for f in np.linspace(0, 1, int(np.ceil(np.linalg.norm(b - a) / 0.01)) + 1)]
        swept = np.concatenate([own + c for c in centres])
        swept = np.concatenate([swept, np.zeros((len(swept), 1))], 1)  # room_spot reads xy only
        sh = ex.shape(other)
        spot = drawer.room_spot(ex, other, swept, 0.5 * max(sh.length, sh.width))
        if spot is None:
            continue
        ex.log.append(f"move {other} out of the way of pushing {name}")
        if not (yield from grasp.pick(ex, other)):
            raise LeafFailed(f"could not grasp {other} to clear the way for {name}")
        yield from place.put_down(ex, other, spot + (ex.obj_pos(other)[:2] - ex.shape(other).center), sh.bottom)
        return True
    return False
