"""Fixture leaves (open / close / turnon / turnoff): the joint that reads the state, then
a drawer pull or push (slide joint), a sweep about the hinge (a door) or a knob turn; and
shut-to-grasp, a drawer shut and reopened around the pick of an object under it."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import GRIPPER_MAX_OPENING
from srwm.labeling.sources.expert.planner import Step
from srwm.labeling.sources.expert.skills import drawer, grasp, hinge, knob, place


def open_(ex, st):
    yield from drawer.make_room(ex, st)
    yield from actuate(ex, st)


def actuate(ex, st):
    """Drive the step's joint to the value LIBERO reads as the step's state."""
    jname, fobj, state = ex.fixture_step(st)
    q = geo.joint_qpos(ex.sim, jname)
    qg = ex.q_goal(fobj, state, q)
    sgn = 1.0 if qg > q else -1.0
    if geo.is_slide(ex.sim, jname):
        if state == "open":  # pull out by the handle; shutting is a push
            shut = ex.q_goal(fobj, "closed", q)
            if abs(q - shut) < ex.cfg.drag_min_open:
                u = sgn * geo.joint_axis_world(ex.sim, jname)[1]
                u[2] = 0
                u /= np.linalg.norm(u)
                pull = drawer.hook_open if drawer.handle_low(ex, jname, u) else drawer.pull_open
                yield from pull(ex, st, jname, qg, sgn)
            q = geo.joint_qpos(ex.sim, jname)
            if sgn * (q - qg) <= 0 and abs(q - shut) >= ex.cfg.drag_min_open:
                yield from drawer.drag_from_inside(ex, st, jname, qg, sgn)
        else:
            yield from drawer.push_shut(ex, st, jname, qg, sgn)
    elif state in ("on", "off"):
        yield from knob.turn(ex, st, jname, qg, sgn)
    elif state == "open" and hinge.is_shut(ex, fobj, jname, q):
        yield from hinge.pull_open(ex, st, jname, qg, sgn)  # nothing to push from inside yet
        q = geo.joint_qpos(ex.sim, jname)
        if sgn * (q - qg) <= 0 and not hinge.is_shut(ex, fobj, jname, q):
            yield from hinge.sweep(ex, st, jname, qg, sgn)  # the rest of the way from inside
    else:
        yield from hinge.sweep(ex, st, jname, qg, sgn)


def shut_to_grasp(ex, step):
    """A narrow object bound for an open drawer that the hand cannot come down to, the drawer
    hanging over it (the pudding's across grasp puts the hand's long side under the drawer):
    shut the drawer, set the object down clear of the drawer's path, pull the drawer open
    again. Nothing happens (no action) for any other step."""
    name = step.target
    sh = ex.shape(name)
    if step.leaf is None or step.leaf.predicate != "in" or sh.width > GRIPPER_MAX_OPENING - ex.cfg.grasp_width_margin:
        return
    ent = ex.articulated_entity(step.goal) if step.goal in ex.inner.object_sites_dict else None
    if ent is None:
        return
    jname, fobj = ex.articulation(ent)
    if not geo.is_slide(ex.sim, jname):
        return
    q = geo.joint_qpos(ex.sim, jname)
    shut = ex.q_goal(fobj, "closed", q)
    if abs(q - shut) < ex.cfg.drag_min_open:
        return
    p = np.array([*sh.center, max(sh.bottom + 0.015, sh.top - ex.cfg.grasp_depth)])
    others = ex.obstacle_points(exclude=(name,))
    if ex.gripper_hits(p, sh.short_axis, others) == 0:
        return
    part = ex.part_cloud(jname)
    if not any(ex.gripper_hits(np.array([*(sh.center + sl * sh.long_axis), p[2]]), c, part)
               for c in (sh.short_axis, sh.long_axis) for sl in (-0.01, 0.0, 0.01)):
        return
    ex.log.append(f"shut {ent} to make room for {name}")
    yield from drawer.push_shut(ex, step, jname, shut, 1.0 if shut > q else -1.0)
    q = geo.joint_qpos(ex.sim, jname)
    _, axis = geo.joint_axis_world(ex.sim, jname)
    part = ex.part_cloud(jname)
    swept = np.concatenate([part + f * axis * (ex.q_goal(fobj, "open", q) - q) for f in np.linspace(0, 1, 6)])
    spot = drawer.room_spot(ex, name, swept, 0.5 * max(sh.length, sh.width))
    if spot is not None and (yield from grasp.pick(ex, name)):
        origin = spot + (ex.obj_pos(name)[:2] - ex.shape(name).center)
        yield from place.put_down(ex, name, origin, sh.bottom)
    yield from actuate(ex, Step("open", None, ent, "open", implicit=True))
