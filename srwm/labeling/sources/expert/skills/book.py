"""Lay a standing slab (a book) into a shelf layer too low for it upright.

A region closed from above (a ray up from it meets its own container: a shelf's board) whose
opening is lower than the standing object but taller than its thickness takes it lying flat,
carried in through the container's open side:

    grasp   top down across the thickness, at the middle of the top edge (`grasp.pick`)
    turn    in front of the opening, high enough for the swing: the hand turned until it
            points in along the entry direction u, the fingers closing vertically; the
            book now lies flat ahead of the fingers, its base end (the body origin, what
            LIBERO's `In` tests) leading
    enter   lowered until its underside is `book_entry_gap` over the floor (the hand's
            housing, then upright below the fingers, over the support in front), on the lane
            clearest of the other objects (`_lane`), straight in along u while the fingertips
            stay `book_hand_margin` short of the front
    release lowered toward the floor, let go, the hand backed out along -u and lifted

LIBERO counts the book in as soon as its leading end is: the episode (which stops
`post_success_steps` after success) normally ends during `enter`, the book still held, as in
the desk caddy's compartments. A layer on the support itself (a shelf's bottom layer on the
table) is not planned here: the upright housing cannot come that low.

Functions take the `Expert` instance (`ex`); the skills are generators of actions.
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN
from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.sources.expert.skills import grasp
from srwm.labeling.sources.expert.skills.side_geometry import dense, hand_local, open_side, own_bodies, ray

Z = np.array([0.0, 0.0, 1.0])


def lay_in_plan(ex, st):
    """For an `in` step of a standing slab into a region closed from above that it fits only
    lying flat: dict(u: (2,) entry direction, floor, ceil: z of the layer's floor and ceiling,
    front: entry-axis coordinate of the container's front, own: its bodies). None otherwise."""
    cfg = ex.cfg
    if st is None or st.kind != "pick_place" or st.leaf is None or st.leaf.predicate != "in":
        return None
    goal, name = st.goal, st.target
    if goal not in ex.inner.object_sites_dict or name not in ex.inner.objects_dict:
        return None
    sh = ex.shape(name)
    if not (sh.width <= cfg.book_max_thickness and sh.length >= 2 * sh.width and sh.height >= 2 * sh.width):
        return None
    model, data = geo.raw(ex.sim)
    if np.array(data.xmat[ex.body_id(name)]).reshape(3, 3)[2, 2] < 0.9 and not ex.holding(name):
        return None  # not standing on its base
    c, _, half, _, _ = ex.region_box(goal)
    own = own_bodies(ex, goal)
    up = ray(ex, c, Z, own, 0.3)
    if up is None:
        return None  # open above: a top-down place
    ceil = float(c[2] + up)
    floor = ex.surface_z([c[:2]], c[2], skip=(name,))
    if floor is None:
        return None
    room = ceil - floor
    if sh.height + cfg.book_min_room <= room or sh.width + cfg.book_min_room > room:
        return None  # fits standing (side entry / top down), or not even lying
    # the open side: of the container frame's horizontal axes, one along which rays out of the
    # layer meet nothing of the container; the one facing the robot where several do
    mid = np.array([*c[:2], 0.5 * (floor + ceil)])
    e = open_side(ex, goal, mid, own, np.asarray(ex.robot.base_pos)[:2])
    if e is None:
        return None
    u = -e[:2]
    lat = np.array([-u[1], u[0]])
    pts = dense(ex, own)
    near = pts[(np.abs((pts[:, :2] - c[:2]) @ lat) < float(np.abs(half @ np.abs(lat))))
               & (pts[:, 2] > floor - 0.03) & (pts[:, 2] < ceil + 0.03)]
    front = float((near[:, :2] @ u).min()) if len(near) else float(c[:2] @ u - np.abs(half) @ np.abs(u))
    # turned flat, the hand's housing spans the (vertical) closing axis below the fingers, over
    # the support in front of the container: a layer too close to that support (a shelf's
    # bottom layer on the table) cannot take the book from the hand
    support = ex.surface_z([u * (front - 0.1) + lat * float(c[:2] @ lat)], floor + 0.3,
                           skip=tuple(ex.inner.objects_dict))
    support = floor if support is None else min(floor, support)
    hand_low = float((hand_local(ex) @ ex.frame_for_near(np.array([*u, 0.0]), Z).T)[:, 2].min())
    z_in = max(floor + cfg.book_entry_gap + 0.5 * sh.width, support + 0.012 - hand_low)
    if z_in + 0.5 * sh.width + 0.005 > ceil:
        return None
    return dict(u=u, floor=float(floor), ceil=ceil, front=front, own=own)


def _move(ex, *args, **kw):
    """`ex.move`, logging where it stopped short (a stall: something in the way)."""
    ok = yield from ex.move(*args, **kw)
    if not ok:
        ex.log.append(f"lay-in move to {np.round(args[0], 3).tolist()} stopped at {np.round(ex.eef_pos(), 3).tolist()}"
                      f" (turn error {ex.ori_err(args[1]):.2f})")
    return ok


def _lane(ex, name, info, cen, half, P, H, s_stage, s_goal, z_top, z_in):
    """The lateral eef coordinate of the way in (stage column down, then straight in) where the
    book (points P, relative to the eef) keeps inside the region's width and clear of the
    other objects and the hand (H) clear of them and of the container: fewest clashes, then
    nearest the region's centre line."""
    from scipy.spatial import cKDTree

    u = np.asarray(info["u"], float)
    lat = np.array([-u[1], u[0]])
    others = ex.obstacle_points(exclude=(name,))
    own = dense(ex, info["own"], step=0.008)
    t_book = cKDTree(others) if len(others) else None
    t_hand = cKDTree(np.concatenate([others, own])) if len(others) + len(own) else None
    l_c, w = float(cen[:2] @ lat), float(np.abs(half) @ np.abs(lat))
    p_l = P[:, :2] @ lat
    path = [(s_stage, z) for z in np.linspace(z_in, z_top, 4)] + [(s, z_in) for s in np.linspace(s_stage, s_goal, 5)]
    best = None
    for l in np.arange(l_c - w, l_c + w + 1e-9, 0.01):
        if l + p_l.min() < l_c - w + 0.01 or l + p_l.max() > l_c + w - 0.01:
            continue
        hits = 0
        for s, z in path:
            o = np.array([*(u * s + lat * l), z])
            if t_book is not None:
                hits += sum(len(x) > 0 for x in t_book.query_ball_point(P[::4] + o, 0.012))
            if t_hand is not None:
                hits += sum(len(x) > 0 for x in t_hand.query_ball_point(H[::4] + o, 0.01))
        cost = (hits, abs(l - l_c))
        if best is None or cost < best[0]:
            best = (cost, l)
    if best is None:
        raise LeafFailed(f"{name} is too long for {info.get('goal', 'the region')} lying flat")
    if best[0][0]:
        ex.log.append(f"lay-in lane for {name}: {best[0][0]} clashes")
    return best[1]


def lay_in(ex, step, info):
    """See the module docstring. Raises LeafFailed when the grasp fails or the book is dropped."""
    cfg = ex.cfg
    name = step.target
    u = np.asarray(info["u"], float)
    u3 = np.array([*u, 0.0])
    lat = np.array([-u[1], u[0]])
    floor, front = info["floor"], info["front"]
    cen, _, half, _, _ = ex.region_box(step.goal)
    if not ex.holding(name):
        if not (yield from grasp.pick(ex, name)):
            raise LeafFailed(f"could not grasp {name}")
    b = ex.body_id(name)

    def lying(R_in):
        """(book points, origin, hand points) relative to the eef once the hand is at R_in,
        the book as it is held now; the hand's lead along u and lowest point."""
        eef, Rn = ex.eef_pos(), ex.eef_mat()
        T = R_in @ Rn.T
        P = (ex.cloud(b) - eef) @ T.T
        o = (ex.obj_pos(name) - eef) @ T.T
        H = hand_local(ex) @ R_in.T
        return P, o, H

    R_in = ex.frame_for_near(u3, Z)
    P, o, H = lying(R_in)
    eef = ex.eef_pos()
    reach = float(np.linalg.norm(P, axis=1).max())  # the book's swing about the hand
    far, bot = float((P[:, :2] @ u).max()), float(P[:, 2].min())
    lead, hand_low = float((H[:, :2] @ u).max()), float(H[:, 2].min())
    # the hand's lowest point (its housing spans the closing axis, then vertical) stays outside
    # the container, over the support there
    s_stage = front - cfg.book_stage_gap - far
    table = ex.surface_z([u * (s_stage - 0.06) + lat * float(cen[:2] @ lat)], floor + 0.3,
                         skip=tuple(ex.inner.objects_dict))
    hand_floor = floor if table is None else min(floor, table)
    z_in = max(floor + cfg.book_entry_gap - bot, hand_floor + 0.012 - hand_low)
    # as deep as the region's centre, the fingertips short of the front
    s_goal = min(float(cen[:2] @ u) - float(o[:2] @ u), front - cfg.book_hand_margin - lead)
    s_turn = s_stage - 0.03
    z_turn = max(ex.cruise_z(eef, u * s_turn, exclude=(name,)) + max(reach, -hand_low), floor + reach + 0.03, eef[2])
    l_eef = _lane(ex, name, info, cen, half, P, H, s_stage, s_goal, z_turn, z_in)
    depth = s_goal + float(o[:2] @ u) - (float(cen[:2] @ u) - float(np.abs(half) @ np.abs(u)))
    ex.log.append(f"lay {name} flat into {step.goal}: origin {depth:.3f} into the region, lane {l_eef:.3f}")
    turn_xy = u * s_turn + lat * l_eef
    yield from _move(ex, [*eef[:2], z_turn], None, CLOSE, tol=0.015, max_steps=80)
    yield from _move(ex, [*turn_xy, z_turn], None, CLOSE, tol=0.01, max_steps=200)
    yield from _move(ex, [*turn_xy, z_turn], R_in, CLOSE, tol=0.01, rot_tol=0.04, max_steps=200)
    if not ex.holding(name):
        raise LeafFailed(f"dropped {name} turning it flat")
    # the book as it now lies in the hand (closed loop): its leading end and underside
    P, o, H = lying(R_in)
    far, bot = float((P[:, :2] @ u).max()), float(P[:, 2].min())
    s_stage = front - cfg.book_stage_gap - far
    z_in = max(floor + cfg.book_entry_gap - bot, hand_floor + 0.012 - hand_low)
    s_goal = min(float(cen[:2] @ u) - float(o[:2] @ u), front - cfg.book_hand_margin - lead)
    yield from _move(ex, [*(u * s_stage + lat * l_eef), z_turn], R_in, CLOSE, tol=0.01, max_steps=120)
    yield from _move(ex, [*(u * s_stage + lat * l_eef), z_in], R_in, CLOSE, tol=0.006, max_steps=120)
    # LIBERO counts the book in as soon as its leading end is (its weight still on the hand):
    # the episode ends there, as it does in the caddy's compartments
    yield from _move(ex, [*(u * s_goal + lat * l_eef), z_in], R_in, CLOSE, tol=0.005, max_steps=200,
                     v_max=cfg.v_fine)
    z_rel = max(floor + 0.004 - bot, hand_floor + 0.006 - hand_low)
    yield from _move(ex, [*ex.eef_pos()[:2], z_rel], R_in, CLOSE, tol=0.004, max_steps=60, v_max=cfg.v_fine,
                     stop=lambda: ex.touching(name))
    yield from ex.hold(cfg.release_steps, OPEN, R_in)
    back = ex.eef_pos() - u3 * 0.1
    yield from _move(ex, back, R_in, OPEN, tol=0.015, max_steps=60)
    yield from _move(ex, back + Z * 0.08, R_in, OPEN, tol=0.015, max_steps=40)
