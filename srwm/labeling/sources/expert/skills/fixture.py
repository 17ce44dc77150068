"""Fixture leaves (open / close / turnon / turnoff): the joint that reads the state, then
a drawer pull or push (slide joint), a sweep about the hinge (a door) or a knob turn."""

from __future__ import annotations

import mujoco
import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.skills import drawer, hinge, knob


def open_(ex, st):
    yield from drawer.make_room(ex, st)
    yield from actuate(ex, st)


def actuate(ex, st):
    """Drive the step's joint to the value LIBERO reads as the step's state."""
    jname, fobj, state = ex.fixture_step(st)
    model, _ = geo.raw(ex.sim)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
    q = geo.joint_qpos(ex.sim, jname)
    qg = ex.q_goal(fobj, state, q)
    sgn = 1.0 if qg > q else -1.0
    if int(model.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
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
