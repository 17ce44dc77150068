"""Privileged-state scripted expert for LIBERO tasks (issue 3).

The expert reads object poses, sites and joints straight from the MuJoCo simulator
(the model never does) and emits LIBERO's 7-D OSC_POSE delta actions: `a[:3]` is a
position delta in units of 0.05 m, `a[3:6]` an axis-angle delta in units of 0.5 rad
(world frame, applied on the left), `a[6]` the gripper (-1 open, +1 close).

What to do comes from the TaskSpec alone: every goal leaf is turned into a skill by
its predicate and the kind of its receptacle, never by task name or language.

    relation on/in  -> pick(target) then place(target, receptacle); on an inclined shelf
                       (a tilted site box) the object is laid down along it (`lay_down`);
                       into a region closed from above it goes in sideways (`side_entry`);
                       flat wide objects bound for a table zone are pushed there
    open / close    -> drawer: grasp handle and pull / push the front shut (an object a later
                       step picks up is first moved from under the drawer's path: `make_room`)
                       hinged door: sweep the door about its hinge
    turnon / turnoff-> rotate the knob by pushing its lever sideways

Ordering (`plan_order`): opening leaves first, relation leaves next, closing leaves
last; an `in` leaf whose container is a closed articulated fixture gets an implicit
"open it" step first. Every skill is closed loop (it re-reads the scene each step), so
an expert constructed on any state -- e.g. after an injected deviation -- re-plans from
there: satisfied leaves are skipped and a held object is carried on.

Motion is demonstrator-like: approach above, descend, grasp, lift to a cruise height
that clears the scene, transport, align, lower, release, retreat. Actions are
proportional-control deltas with a speed cap and a slew-rate limit, so they are smooth
and bounded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.taskspec import GoalLeaf, TaskSpec

POS_SCALE = 0.05  # metres per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit action
OPEN, CLOSE = -1.0, 1.0
GRIPPER_MAX_OPENING = 0.08


@dataclass
class ExpertConfig:
    gain: float = 1.0  # action per unit (error / POS_SCALE)
    v_max: float = 0.75  # cap on |a[:3]|
    v_fine: float = 0.35  # cap near contact (descend / lower / push)
    slew: float = 0.25  # max change of each action component per step
    rot_gain: float = 1.0
    w_max: float = 0.6
    clearance: float = 0.07  # cruise height above everything between here and there
    grip_steps: int = 14
    release_steps: int = 10
    post_success_steps: int = 10
    max_attempts: int = 3
    max_steps: int = 1500
    stall_steps: int = 15  # a move that makes no progress for this many steps gives up
    lay_tilt_deg: float = 30.0  # laying an object on a shelf: its held end this far above level
    lay_shift: float = 0.02  # ... and the object this far toward its base end from the region centre


def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of rotation matrix R."""
    cos = np.clip((np.trace(R) - 1) / 2, -1, 1)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(v)
    if n < 1e-9:  # angle ~ pi
        w, vecs = np.linalg.eigh((R + np.eye(3)) / 2)
        return vecs[:, -1] * ang
    return v / n * ang


def _rot(axis: np.ndarray, ang: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


class LeafFailed(RuntimeError):
    pass


@dataclass
class Step:
    """One planned skill: kind in {pick_place, open, close, turnon, turnoff}."""

    kind: str
    leaf: GoalLeaf | None
    target: str  # object / fixture site
    goal: str  # receptacle / desired state
    implicit: bool = False  # a precondition the goal does not name

    def describe(self) -> str:
        return f"{self.kind}({self.target} -> {self.goal}){' [implicit]' if self.implicit else ''}"


def plan_order(spec: TaskSpec) -> list[Step]:
    """Order the goal leaves into skills (see module docstring)."""
    opening, relations, closing = [], [], []
    fixture_of_region = {}
    for lf in spec.goal_leaves:
        if lf.kind == "fixture":
            fixture_of_region[lf.target] = lf
    for lf in spec.goal_leaves:
        if lf.kind == "relation":
            relations.append(Step("pick_place", lf, lf.target, lf.goal))
        elif lf.kind == "fixture":
            kind = {"open": "open", "close": "close", "turnon": "turnon", "turnoff": "turnoff"}[lf.predicate]
            (closing if kind in ("close", "turnoff") else opening).append(Step(kind, lf, lf.target, lf.goal))
        else:
            raise LeafFailed(f"unsupported leaf kind {lf.kind!r} ({lf.predicate})")
    pre = []
    for st in relations:
        if st.leaf.predicate == "in":
            region = spec.regions.get(st.goal)
            if region is not None and region.kind == "fixture_site":
                pre.append(Step("open", None, st.goal, "open", implicit=True))
    # an explicit open of the same region already covers the implicit one
    explicit = {s.target for s in opening if s.kind == "open"}
    pre = [p for p in pre if p.target not in explicit]
    return pre + opening + relations + closing


class Expert:
    """Closed-loop scripted expert on a live LIBERO env (ControlEnv / OffScreenRenderEnv).

    `act()` returns the next action; `done` turns true `post_success_steps` after the
    task succeeds (or when the plan is exhausted / failed).
    """

    def __init__(self, env, spec: TaskSpec, config: ExpertConfig | None = None):
        self.env = env
        self.inner = env.env if hasattr(env, "env") else env
        self.sim = self.inner.sim
        self.spec = spec
        self.cfg = config or ExpertConfig()
        self.robot = self.inner.robots[0]
        self.log: list[str] = []
        self.steps = self._resolve_implicit(plan_order(spec))
        self._prev = np.zeros(7)
        self._prev[6] = OPEN if self._gripper_opening() > 0.03 else CLOSE
        self._clouds: dict[int, geo.BodyCloud] = {}
        self._init_frames()
        self.current: Step | None = None
        self.failed = False
        self._after_success = 0
        self._gen = self._run()
        self.done = False

    # ----------------------------------------------------------------- scene reads
    def _init_frames(self):
        model, data = geo.raw(self.sim)
        import mujoco

        R = self.eef_mat()
        # "down" orientation: the eef z axis points to -z world; keep the current yaw
        z = np.array([0, 0, -1.0])
        x = R[:, 0] - z * (R[:, 0] @ z)
        x /= np.linalg.norm(x)
        self.R_down = np.stack([x, np.cross(z, x), z], 1)
        g1 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "gripper0_finger1_pad_collision")
        g2 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "gripper0_finger2_pad_collision")
        c = data.geom_xpos[g1] - data.geom_xpos[g2]
        self._close_local = R.T @ (c / np.linalg.norm(c))  # closing axis in eef frame
        self._pad_geoms = (g1, g2)
        c0 = self.R_down @ self._close_local
        self._yaw0 = np.arctan2(c0[1], c0[0])
        self._gripper_geoms = set()
        for g in range(model.ngeom):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if name.startswith("gripper0_"):
                self._gripper_geoms.add(g)

    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.robot.eef_site_id])

    def eef_mat(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.robot.eef_site_id]).reshape(3, 3)

    def _gripper_opening(self) -> float:
        q = self.sim.data.qpos[self.robot._ref_gripper_joint_pos_indexes]
        return float(abs(q[0]) + abs(q[1]))

    def body_id(self, name: str) -> int:
        return self.inner.obj_body_id[name]

    def cloud(self, body: int) -> np.ndarray:
        if body not in self._clouds:
            self._clouds[body] = geo.BodyCloud(self.sim, body)
        return self._clouds[body].world(self.sim)

    def shape(self, name: str) -> geo.Shape:
        return geo.shape_of(self.cloud(self.body_id(name)))

    def obj_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.body_id(name)])

    def leaf_true(self, leaf: GoalLeaf) -> bool:
        return bool(self.inner._eval_predicate([leaf.predicate, *leaf.args]))

    def success(self) -> bool:
        return bool(self.inner._check_success())

    def _contacts(self, body_a: int, bodies_b: set[int]) -> bool:
        model, data = geo.raw(self.sim)
        sa = set(geo.subtree(model, body_a))
        for i in range(data.ncon):
            c = data.contact[i]
            b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
            if (b1 in sa and b2 in bodies_b) or (b2 in sa and b1 in bodies_b):
                return True
        return False

    def holding(self, name: str) -> bool:
        """Both finger pads touch the object and the gripper is not shut."""
        model, data = geo.raw(self.sim)
        sa = set(geo.subtree(model, self.body_id(name)))
        touched = set()
        for i in range(data.ncon):
            c = data.contact[i]
            for g, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if g in self._pad_geoms and model.geom_bodyid[other] in sa:
                    touched.add(g)
        return len(touched) == 2 and self._gripper_opening() > 0.004

    def scene_top(self, xy_a, xy_b, exclude=(), margin=0.06) -> float:
        """Highest point of any object/fixture near the straight segment a->b (xy)."""
        a, b = np.asarray(xy_a[:2]), np.asarray(xy_b[:2])
        top = 0.0
        d = b - a
        L2 = max(float(d @ d), 1e-9)
        ex = {self.body_id(n) for n in exclude}
        for name in list(self.inner.objects_dict) + list(self.inner.fixtures_dict):
            bid = self.body_id(name)
            if bid in ex:
                continue
            if "table" in name or name in ("floor",):
                continue
            pts = self.cloud(bid)
            if len(pts) == 0:
                continue
            t = np.clip(((pts[:, :2] - a) @ d) / L2, 0, 1)
            dist = np.linalg.norm(pts[:, :2] - (a + t[:, None] * d), axis=1)
            near = pts[dist < margin]
            if len(near):
                top = max(top, float(near[:, 2].max()))
        return top

    # ----------------------------------------------------------------- control
    def _target_mat(self, yaw) -> np.ndarray:
        if isinstance(yaw, np.ndarray) and yaw.shape == (3, 3):
            return yaw
        return _rotz(yaw) @ self.R_down

    def frame_for_near(self, approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
        """`frame_for`, with the closing axis signed (the two grasps are alike) for the smaller
        turn from the current hand orientation, which keeps the wrist off its joint limits."""
        cands = [self.frame_for(approach, closing), self.frame_for(approach, -np.asarray(closing))]
        R = self.eef_mat()
        return min(cands, key=lambda W: float(np.linalg.norm(_axis_angle(W @ R.T))))

    def frame_for(self, approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
        """eef orientation whose approach (z) axis is `approach` and fingers close along `closing`."""
        e3 = np.array([0, 0, 1.0])
        cl = self._close_local - e3 * (self._close_local @ e3)
        cl /= np.linalg.norm(cl)
        a = approach / np.linalg.norm(approach)
        c = closing - a * (closing @ a)
        c /= np.linalg.norm(c)
        L = np.stack([cl, np.cross(e3, cl), e3], 1)
        W = np.stack([c, np.cross(a, c), a], 1)
        return W @ L.T

    def yaw_for_closing(self, axis_xy: np.ndarray) -> float:
        """Yaw offset (about world z, from R_down) that aligns the closing axis with axis_xy."""
        want = np.arctan2(axis_xy[1], axis_xy[0])
        return _wrap(2 * (want - self._yaw0)) / 2  # modulo pi, smallest rotation

    def _action(self, pos, yaw, grip, v_max) -> np.ndarray:
        cfg = self.cfg
        a = np.zeros(7)
        d = (np.asarray(pos) - self.eef_pos()) / POS_SCALE * cfg.gain
        n = np.linalg.norm(d)
        if n > v_max:
            d *= v_max / n
        a[:3] = d
        if yaw is not None:
            rot = _axis_angle(self._target_mat(yaw) @ self.eef_mat().T) / ROT_SCALE * cfg.rot_gain
            rn = np.linalg.norm(rot)
            if rn > cfg.w_max:
                rot *= cfg.w_max / rn
            a[3:6] = rot
        a[6] = grip
        lim = np.array([cfg.slew] * 6 + [2.0])
        a = self._prev + np.clip(a - self._prev, -lim, lim)
        a[:6] = np.clip(a[:6], -1, 1)
        self._prev = a
        return a

    def _ori_err(self, yaw) -> float:
        if yaw is None:
            return 0.0
        return float(np.linalg.norm(_axis_angle(self._target_mat(yaw) @ self.eef_mat().T)))

    def move(self, pos, yaw=None, grip=None, *, tol=0.006, rot_tol=0.08, max_steps=200,
             v_max=None, stop=None):
        """Servo the eef to pos (and yaw); generator of actions; returns True on arrival."""
        grip = self._prev[6] if grip is None else grip
        v_max = self.cfg.v_max if v_max is None else v_max
        hist = []
        for _ in range(max_steps):
            if stop is not None and stop():
                return True
            p, e = self.eef_pos(), self._ori_err(yaw)
            if np.linalg.norm(np.asarray(pos) - p) < tol and e < rot_tol:
                return True
            hist.append((p, e))
            if len(hist) > self.cfg.stall_steps:  # blocked: no progress in position or orientation
                p0, e0 = hist.pop(0)
                if np.linalg.norm(p - p0) < 0.002 and abs(e - e0) < 0.01:
                    return False
            yield self._action(pos, yaw, grip, v_max)
        return False

    def hold(self, n: int, grip: float, yaw=None):
        p = self.eef_pos()
        for _ in range(n):
            yield self._action(p, yaw, grip, self.cfg.v_fine)

    # ----------------------------------------------------------------- skills
    def grasp_plan(self, name: str):
        """(grasp point, closing-axis yaw) for a top-down grasp of object `name`."""
        sh = self.shape(name)
        eef = self.eef_pos()
        if sh.width <= GRIPPER_MAX_OPENING - 0.012:
            # across the narrow side, at the centre
            p = np.array([*sh.center, max(sh.bottom + 0.015, sh.top - 0.03)])
            if sh.height > 0.12:
                p[2] = sh.top - 0.05
            yaw = self.yaw_for_closing(sh.short_axis)
        elif not self.hollow(name) and (sec := self.section_grasp(name)) is not None:
            p, d = sec  # a solid object too wide overall: pinch a narrow part (a handle, a neck)
            yaw = self.yaw_for_closing(d)
        else:
            # wide hollow object (bowl, plate): pinch the rim where the fingers and hand
            # are clear of the other objects, preferring the side facing the gripper
            others = self.obstacle_points(exclude=(name,))
            d_eef = eef[:2] - sh.center
            ang_eef = np.arctan2(d_eef[1], d_eef[0])
            best = None
            for ang, q, d in self.rim_sides(name, ang_eef):
                hits = self.gripper_hits(q, d, others) + 10 * self.overhead_blocked(q, d, skip=(name,), hand_top=0.4)
                cost = hits * 10.0 + abs(_wrap(ang - ang_eef))
                if best is None or cost < best[0]:
                    best = (cost, q, d)
            _, p, d = best
            yaw = self.yaw_for_closing(d)
        return p, yaw

    def rim_sides(self, name: str, ang0: float = 0.0, shift=(0.0, 0.0), n: int = 24):
        """(angle, rim grasp point, closing axis xy) around a hollow object, its cloud moved by
        `shift` (xy), angles starting at ang0."""
        sh = self.shape(name)
        pts = self.cloud(self.body_id(name))
        c = sh.center + np.asarray(shift)
        for ang in ang0 + np.linspace(-np.pi, np.pi, n, endpoint=False):
            d = np.array([np.cos(ang), np.sin(ang)])
            proj = (pts[:, :2] - sh.center) @ d
            r = float(proj.max())
            rim = pts[proj > r - 0.02]
            q = np.array([*(c + d * (r - 0.012)), max(float(rim[:, 2].max()) - 0.022, sh.bottom + 0.008)])
            yield ang, q, d

    def rim_reachable(self, name: str, shift=(0.0, 0.0), others=None) -> bool:
        """Some rim side (object moved by `shift`) where the fingers are clear and the hand can come
        straight down: nothing over its whole footprint column (an open drawer over the bowl)."""
        others = self.obstacle_points(exclude=(name,)) if others is None else others
        return any(self.gripper_hits(q, d, others) == 0
                   and self.overhead_blocked(q, d, skip=(name,), hand_top=0.4) == 0
                   for _, q, d in self.rim_sides(name, shift=shift, n=12))

    def slide_clear(self, name: str):
        """A hollow object whose rim the hand cannot come down to (something over it): hook the
        closed fingers inside it against the wall ahead and drag it out, the shortest way that
        leaves a rim side clear. Returns False when no such drag is found."""
        sh = self.shape(name)
        pts = self.cloud(self.body_id(name))
        others = self.obstacle_points(exclude=(name,))
        d_eef = self.eef_pos()[:2] - sh.center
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
            if self.gripper_hits(q, side, others) or self.overhead_blocked(q, side, skip=(name,), hand_top=0.4):
                continue
            for s in (0.03, 0.05, 0.07, 0.09, 0.11):
                # dragged 2 cm past the first clear spot (friction, slip), and not into anything
                near = others[(np.linalg.norm(others[:, :2] - (sh.center + (s + 0.02) * e), axis=1) < r + 0.015)
                              & (others[:, 2] < sh.top + 0.01)] if len(others) else others
                if len(near):
                    break
                if self.rim_reachable(name, shift=s * e, others=others):
                    cost = s + 0.01 * abs(_wrap(ang - ang_eef))
                    if best is None or cost < best[0]:
                        best = (cost, q, e, s, side)
                    break
        if best is None:
            return False
        _, q, e, s, side = best
        self.log.append(f"slide {name} {s:.2f} m out from under an overhang")
        yaw = self.yaw_for_closing(side)
        if self._gripper_opening() > 0.01:
            yield from self.hold(self.cfg.grip_steps, CLOSE)
        yield from self._approach_from_above(q, yaw, CLOSE)
        yield from self.move(self.eef_pos() + [*(e * (s + 0.02)), 0.0], yaw, CLOSE, tol=0.006, max_steps=120,
                             v_max=self.cfg.v_fine)
        yield from self.move(self.eef_pos() + [0, 0, 0.08], yaw, CLOSE, tol=0.015, max_steps=50)
        return True

    def hollow(self, name: str) -> bool:
        """Open on top (bowl, plate, basket): the middle of the footprint is low."""
        sh = self.shape(name)
        pts = self.cloud(self.body_id(name))
        mid = pts[np.linalg.norm(pts[:, :2] - sh.center, axis=1) < 0.2 * min(sh.length, sh.width) + 0.005]
        return len(mid) == 0 or float(mid[:, 2].max()) < sh.bottom + 0.5 * sh.height

    def section_grasp(self, name: str, open_half: float = 0.04):
        """(grasp point, closing axis xy) pinching the part of a wide solid object that fits
        between the fingers, with the open fingers and the hand clear of the rest of it and of
        the scene; nearest the centre of mass first. None when no part fits."""
        model, data = geo.raw(self.sim)
        pts = self.cloud(self.body_id(name))
        com = np.array(data.xipos[self.body_id(name)][:2])
        others = self.obstacle_points(exclude=(name,))
        sh = self.shape(name)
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
                    if self.gripper_hits(q, d, others):
                        continue
                    cost = float(np.linalg.norm(g - com))
                    if best is None or cost < best[0]:
                        best = (cost, q, d)
        return None if best is None else (best[1], best[2])

    def obstacle_points(self, exclude=()) -> np.ndarray:
        ex = {self.body_id(n) for n in exclude}
        out = []
        for name in list(self.inner.objects_dict) + list(self.inner.fixtures_dict):
            bid = self.body_id(name)
            if bid in ex or "table" in name or name == "floor":
                continue
            out.append(self.cloud(bid))
        return np.concatenate(out) if out else np.zeros((0, 3))

    def overhead_blocked(self, p, closing_xy, skip=(), height: float = 0.4, hand_top: float = 0.12) -> int:
        """How many vertical rays over the hand's footprint at p meet something (an open drawer
        over the object) on the way up: the hand could not come down there. The wide hand's
        footprint is looked up to `hand_top` above p, the narrow wrist column to `height`."""
        import mujoco

        model, data = geo.raw(self.sim)
        d = np.asarray(closing_xy, dtype=float) / np.linalg.norm(closing_xy)
        n = np.array([-d[1], d[0]])
        skip_b = set(self._robot_bodies())
        for nm in skip:
            skip_b.update(geo.subtree(model, self.body_id(nm)))
        gid = np.zeros(1, np.int32)
        count = 0
        # the wide hand just above the fingers, then the narrow wrist and forearm column
        rays = [(a, b, hand_top) for a in (-0.09, -0.06, 0.06, 0.09) for b in (-0.03, 0.0, 0.03)]
        rays += [(a, b, height) for a in (-0.035, 0.0, 0.035) for b in (-0.035, 0.0, 0.035)]
        for a, b, top in rays:
            z = float(p[2]) + 0.03
            xy = p[:2] + a * d + b * n
            for _ in range(6):
                dist = mujoco.mj_ray(model, data, np.array([xy[0], xy[1], z]), np.array([0, 0, 1.0]), None, 1, -1, gid)
                if dist < 0 or z + dist > p[2] + top:
                    break
                g = int(gid[0])
                if int(model.geom_bodyid[g]) in skip_b or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
                    z = z + dist + 1e-4
                    continue
                count += 1
                break
        return count

    @staticmethod
    def gripper_hits(p, closing_xy, pts, margin=0.008) -> int:
        """How many obstacle points a top-down gripper at p (closing along closing_xy) would touch."""
        if len(pts) == 0:
            return 0
        d = np.asarray(closing_xy) / np.linalg.norm(closing_xy)
        n = np.array([-d[1], d[0]])
        rel = pts[:, :2] - p[:2]
        u, v, z = np.abs(rel @ d), np.abs(rel @ n), pts[:, 2] - p[2]
        fingers = (u < 0.055 + margin) & (v < 0.013 + margin) & (z > -0.01) & (z < 0.07)
        hand = (u < 0.11 + margin) & (v < 0.035 + margin) & (z >= 0.05) & (z < 0.16)
        return int(fingers.sum() + hand.sum())

    def cruise_z(self, a, b, exclude=(), carried_below=0.0) -> float:
        top = self.scene_top(a, b, exclude=exclude)
        return max(top + self.cfg.clearance + carried_below, float(self.eef_pos()[2]) if False else 0.0)

    def pick(self, name: str):
        cfg = self.cfg
        for attempt in range(cfg.max_attempts):
            if self.holding(name):
                return True
            if (self.shape(name).width > GRIPPER_MAX_OPENING - 0.012 and self.hollow(name)
                    and not self.rim_reachable(name)):
                yield from self.slide_clear(name)
            gp, yaw = self.grasp_plan(name)
            sh = self.shape(name)
            lay = self.lying_place(self.current)
            if lay is not None and sh.length - sh.width < 0.01:
                # a round object to be laid down: fingers across the axis it will be tipped about
                yaw = self.yaw_for_closing(lay[2])
            eef = self.eef_pos()
            z_cruise = max(self.cruise_z(eef, gp, exclude=()), gp[2] + 0.08)
            if self._prev[6] > 0 or self._gripper_opening() < 0.06:
                yield from self.hold(6, OPEN)
            if eef[2] < z_cruise - 0.02 and np.linalg.norm(eef[:2] - gp[:2]) > 0.03:
                yield from self.move([*eef[:2], z_cruise], None, OPEN, tol=0.02, max_steps=60)
            yield from self.move([*gp[:2], z_cruise], yaw, OPEN, tol=0.01, max_steps=150)
            yield from self.move([*gp[:2], gp[2] + 0.04], yaw, OPEN, tol=0.008, max_steps=60)
            gp, yaw2 = self.grasp_plan(name)  # re-read: the object may have been nudged
            yield from self.move(gp, yaw, OPEN, tol=0.006, max_steps=60, v_max=cfg.v_fine)
            yield from self.hold(cfg.grip_steps, CLOSE, yaw)
            lift = self.eef_pos() + [0, 0, 0.05]
            yield from self.move(lift, yaw, CLOSE, tol=0.01, max_steps=30, v_max=cfg.v_fine)
            if self.holding(name):
                return True
            self.log.append(f"grasp of {name} failed (attempt {attempt + 1})")
            yield from self.hold(8, OPEN, yaw)
            yield from self.move(self.eef_pos() + [0, 0, 0.06], yaw, OPEN, tol=0.01, max_steps=30)
        return False

    def _robot_bodies(self) -> set[int]:
        if not hasattr(self, "_robot_body_set"):
            import mujoco

            model, _ = geo.raw(self.sim)
            self._robot_body_set = {
                b for b in range(model.nbody)
                if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(("robot0_", "gripper0_", "mount0_"))
            }
        return self._robot_body_set

    def surface_z(self, xys, z_from: float, skip=()) -> float | None:
        """Highest collision surface met by vertical rays cast down from z_from at each xy,
        looking through the robot and the bodies in `skip` (e.g. the carried object)."""
        import mujoco

        model, data = geo.raw(self.sim)
        skip_b = set(self._robot_bodies())
        for n in skip:
            skip_b.update(geo.subtree(model, self.body_id(n)))
        gid = np.zeros(1, np.int32)
        best = None
        for xy in xys:
            z = float(z_from)
            for _ in range(12):
                d = mujoco.mj_ray(model, data, np.array([xy[0], xy[1], z]), np.array([0, 0, -1.0]), None, 1, -1, gid)
                if d < 0:
                    break
                g = int(gid[0])
                hit = z - d
                if int(model.geom_bodyid[g]) in skip_b or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
                    z = hit - 1e-4
                    continue
                best = hit if best is None else max(best, hit)
                break
        return best

    def region_box(self, leaf_goal: str):
        """(centre, horizontal unit axes (2, 2), horizontal half sizes (2,), z bottom, z top) of a site's box."""
        model, data = geo.raw(self.sim)
        site = self.inner.object_sites_dict[leaf_goal]
        sid = model.site(site.name).id
        M = data.site_xmat[sid].reshape(3, 3)
        size = np.asarray(site.size, dtype=float)
        half = np.abs(M @ size)  # LIBERO's own (axis-aligned) reading of the box
        c = np.array(data.site_xpos[sid])
        return c, np.eye(2), half[:2], float(c[2] - half[2]), float(c[2] + half[2])

    def place_target(self, name: str, leaf_goal: str, predicate: str):
        """(goal xy, floor z under the object, container box or None). The goal xy is for the
        body origin (what LIBERO tests), or for the footprint centre when going into a box."""
        model, data = geo.raw(self.sim)
        box = None
        if leaf_goal in self.inner.object_sites_dict:
            site = self.inner.object_sites_dict[leaf_goal]
            sid = model.site(site.name).id
            xy = np.array(data.site_xpos[sid][:2])
            pts = self.cloud(int(model.site_bodyid[sid]))
            if predicate == "in":
                box = self.region_box(leaf_goal)
            # the footprint as it will be once `place` has turned it to fit the opening
            turn = self.place_yaw(name, 0.0, box)
            floor = self._floor(name, xy, pts, box, turn)
            xy2 = self.free_spot(name, leaf_goal, xy, floor, box, turn=turn)
            if np.linalg.norm(xy2 - xy) > 1e-6:
                xy, floor = xy2, self._floor(name, xy2, pts, box, turn)
        else:
            xy = self.obj_pos(leaf_goal)[:2]
            floor = self._floor(name, xy, self.cloud(self.body_id(leaf_goal)), None)
        return xy, floor, box

    def _floor(self, name, xy, pts, box, turn: float = 0.0) -> float:
        """Height the object's bottom rests at when placed at xy on / in the receptacle (into a
        box: with the footprint turned by `turn`, as `free_spot` placed it)."""
        sh = self.shape(name)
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
            foot = (self.cloud(self.body_id(name))[:, :2] - sh.center) @ _rotz(turn)[:2, :2].T
            ring = [xy] + list(xy + 0.7 * foot[:: max(1, len(foot) // 12)])
        else:
            ring = [xy] + [xy + 0.5 * radius * np.array([np.cos(a), np.sin(a)])
                           for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
        z_from = ztop if ztop is not None else float(pts[:, 2].max()) + 0.05
        hit = self.surface_z(ring, z_from, skip=(name,))
        if hit is not None:
            floor = hit if floor is None or ztop is not None else max(floor, hit)
        if floor is None:
            floor = box[3] if box is not None else float(pts[:, 2].max())
        return floor

    def free_spot(self, name: str, leaf_goal: str, xy: np.ndarray, floor: float, box,
                  margin: float = 0.01, turn: float = 0.0) -> np.ndarray:
        """Where in a site region to put the object so that its footprint keeps clear of the
        objects already there (a second pot on a cook region) and, going into a box, of
        everything standing above its floor (walls, a cabinet frame over a half-open drawer);
        the centre when that is free. `turn` (rad about z) is how far the object will have been
        turned by then."""
        c, _, half, _, _ = self.region_box(leaf_goal)
        names = [n for n in self.inner.objects_dict if n != name]
        if box is not None:
            names += [n for n in self.inner.fixtures_dict if "table" not in n and n != "floor"]
        clouds = [self.cloud(self.body_id(n)) for n in names]
        other = np.concatenate(clouds) if clouds else np.zeros((0, 3))
        if box is not None:
            other = other[other[:, 2] > floor + 0.008]
        other = other[:, :2]
        ref = self.shape(name).center if box is not None else self.obj_pos(name)[:2]
        foot = (self.cloud(self.body_id(name))[:, :2] - ref) @ _rotz(turn)[:2, :2].T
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

    def place_yaw(self, name: str, yaw: float, box) -> float:
        """Turn the carried object so its long side lies along the container's long side
        when the opening is too narrow for it otherwise."""
        if box is None:
            return yaw
        sh = self.shape(name)
        _, axes, half, _, _ = box
        if sh.length / 2 < min(half) - 0.005:
            return yaw
        long_box = axes[int(np.argmax(half))]
        cur = np.arctan2(sh.long_axis[1], sh.long_axis[0])
        want = np.arctan2(long_box[1], long_box[0])
        return yaw + _wrap(2 * (want - cur)) / 2

    def place(self, name: str, leaf: GoalLeaf):
        if self.lying_place(self.current) is not None:
            yield from self.lay_down(name, leaf)
            return
        xy, floor, box = self.place_target(name, leaf.goal, leaf.predicate)
        yield from self.put_down(name, xy, floor, box)

    def lying_place(self, st: Step | None):
        """For an `on` step whose region is an inclined site (its box tilted more than 30 degrees
        off level: a rack shelf), (site position (3,), lay direction e (2,), tip axis h (2,)):
        the object is laid down along the region's long horizontal side, its base end along e
        (away from the robot), tipped about h. None for any other step."""
        if st is None or st.kind != "pick_place" or st.leaf is None or st.leaf.predicate != "on":
            return None
        site = self.inner.object_sites_dict.get(st.goal)
        if site is None:
            return None
        model, data = geo.raw(self.sim)
        sid = model.site(site.name).id
        M = data.site_xmat[sid].reshape(3, 3)
        if M[2, 2] > np.cos(np.radians(30)):
            return None
        size = np.asarray(site.size, dtype=float)
        k = max((0, 1), key=lambda i: size[i] * np.linalg.norm(M[:2, i]))  # longest level-ish side
        e = M[:2, k] / np.linalg.norm(M[:2, k])
        p = np.array(data.site_xpos[sid])
        if e @ (p[:2] - np.asarray(self.robot.base_pos)[:2]) < 0:
            e = -e
        return p, e, np.array([-e[1], e[0]])

    def touching(self, name: str) -> bool:
        """The object touches anything but the robot."""
        model, _ = geo.raw(self.sim)
        own = set(geo.subtree(model, self.body_id(name)))
        rest = set(range(model.nbody)) - own - self._robot_bodies()
        return self._contacts(self.body_id(name), rest)

    def lay_down(self, name: str, leaf: GoalLeaf):
        """Lay a held upright object down on an inclined shelf (see `lying_place`): lift clear,
        tip it about h until its axis runs along the shelf with the held end `lay_tilt_deg`
        raised (the hand stays above the shelf), lower it over the region until it touches, let
        go and back the hand out along its axis. The object rolls the last centimetre into the
        shelf's lip. (Dropped from more than ~1.5 cm it bounces off: the rack's contacts are stiff.)"""
        cfg = self.cfg
        tilt = np.radians(cfg.lay_tilt_deg)
        p, e, h = self.lying_place(self.current)
        model, data = geo.raw(self.sim)
        b = self.body_id(name)
        a_now = np.array(data.xmat[b]).reshape(3, 3)[:, 2]  # base -> top
        if a_now[2] < 0.8:
            raise LeafFailed(f"{name} is not upright in the hand: cannot lay it down")
        pts = self.cloud(b)
        along = (pts - data.xpos[b]) @ a_now
        L = float(along.max())
        radius = float(np.linalg.norm((pts - data.xpos[b]) - along[:, None] * a_now, axis=1).max())
        E = np.array([*e, 0.0])
        a_goal = -E * np.cos(tilt) + np.array([0, 0, 1.0]) * np.sin(tilt)
        ax = np.cross(a_now, a_goal)
        R_goal = _rot(ax, float(np.arccos(np.clip(a_now @ a_goal, -1, 1)))) @ self.eef_mat()
        # the shelf rises on one side of the region (toward its back): aim the axis half a radius
        # up the slope from the region's centre line so the object rolls the last bit into the
        # lip; and shifted toward its base end, which keeps the arm at the other end unfolded
        zs = {sg: self.surface_z([p[:2] + sg * 0.03 * h], p[2] + 0.25, skip=(name,)) for sg in (1, -1)}
        up = max((1, -1), key=lambda sg: -np.inf if zs[sg] is None else zs[sg]) * h
        mid_xy = p[:2] + up * 0.5 * (radius + 0.005) + e * cfg.lay_shift
        z_s = self.surface_z([mid_xy + t * e for t in (-0.04, 0.0, 0.04)], p[2] + 0.25, skip=(name,))
        z_s = p[2] if z_s is None else z_s
        base_goal = np.array([*mid_xy, z_s + radius]) - a_goal * L / 2  # body origin once laid down

        def servo(lift, **kw):
            """Bring the object's origin to base_goal + lift (closed loop on where it is in the hand)."""
            for _ in range(3):
                err = base_goal + [0, 0, lift] - np.array(data.xpos[b])
                if np.linalg.norm(err) < 0.006:
                    break
                yield from self.move(self.eef_pos() + err, R_goal, CLOSE, **kw)

        eef = self.eef_pos()
        z_safe = max(self.cruise_z(eef, base_goal[:2], exclude=(name,)) + L, eef[2] + 0.05)
        yield from self.move([*eef[:2], z_safe], None, CLOSE, tol=0.015, max_steps=80)
        yield from self.move([*eef[:2], z_safe], R_goal, CLOSE, tol=0.02, rot_tol=0.05, max_steps=120)
        travel = self.eef_pos() + (base_goal - np.array(data.xpos[b]))
        yield from self.move([*travel[:2], self.eef_pos()[2]], R_goal, CLOSE, tol=0.01, max_steps=200)
        yield from servo(0.06, tol=0.006, max_steps=80, v_max=cfg.v_fine)
        yield from servo(0.012, tol=0.004, max_steps=60, v_max=0.15, stop=lambda: self.touching(name))
        if not self.touching(name):
            yield from self.move(self.eef_pos() - [0, 0, 0.03], R_goal, CLOSE, tol=0.004, max_steps=40,
                                 v_max=0.1, stop=lambda: self.touching(name))
        yield from self.hold(cfg.release_steps, OPEN, R_goal)
        back = -(self.eef_mat() @ np.array([0, 0, 1.0]))  # out along the hand's approach axis
        yield from self.move(self.eef_pos() + back * 0.08, R_goal, OPEN, tol=0.015, max_steps=50)
        yield from self.move(self.eef_pos() + [0, 0, 0.06], R_goal, OPEN, tol=0.015, max_steps=40)

    def put_down(self, name: str, xy, floor: float, box=None):
        """Carry the held object over xy, lower it until its bottom is at `floor`, release, retreat.
        xy is for the body origin, or with a container `box` for the footprint centre."""
        cfg = self.cfg
        yaw = self.place_yaw(name, self._current_yaw(), box)
        # the point brought over the goal: the body origin (what LIBERO tests), or for a
        # container opening the footprint centre (what has to fit through it)
        ref = (lambda: self.shape(name).center) if box is not None else (lambda: self.obj_pos(name)[:2])
        eef = self.eef_pos()
        off = ref() - eef[:2]  # held fixed while carried
        below = eef[2] - float(self.cloud(self.body_id(name))[:, 2].min())
        goal_eef_xy = xy - off
        z_cruise = max(self.cruise_z(eef, goal_eef_xy, exclude=(name,)) + below, floor + below + 0.06)
        z_cruise = max(z_cruise, eef[2])
        yield from self.move([*eef[:2], z_cruise], yaw, CLOSE, tol=0.015, max_steps=80)
        yield from self.move([*goal_eef_xy, z_cruise], yaw, CLOSE, tol=0.01, max_steps=200)
        # align: correct for the carried object's swing (and turn), then lower
        for _ in range(3):
            goal_eef_xy = xy - (ref() - self.eef_pos()[:2])
            yield from self.move([*goal_eef_xy, z_cruise], yaw, CLOSE, tol=0.006, max_steps=40,
                                 v_max=cfg.v_fine)
        z_release = floor + below + 0.012
        yield from self.move([*goal_eef_xy, z_release], yaw, CLOSE, tol=0.006, max_steps=120,
                             v_max=cfg.v_fine)
        yield from self.hold(cfg.release_steps, OPEN, yaw)
        up = self.eef_pos() + [0, 0, 0.08]
        yield from self.move(up, yaw, OPEN, tol=0.015, max_steps=40)

    def _current_yaw(self) -> float:
        R = self.eef_mat()
        c = R @ self._close_local
        return _wrap(np.arctan2(c[1], c[0]) - self._yaw0)

    def pushable(self, name: str, goal: str) -> bool:
        """Too wide to grasp across, too flat to pinch, and bound for a table zone: push it."""
        region = self.spec.regions.get(goal)
        sh = self.shape(name)
        return (region is not None and region.kind == "table_zone"
                and sh.width > GRIPPER_MAX_OPENING - 0.012 and sh.height < 0.035)

    def push_start(self, name: str, c, d, pts, hollow: bool):
        """Where the hand goes down to push the object from c along d: (xy, z, grip, how far
        behind the centre the fingers ride, closing axis), or None where the way down is blocked. An
        open-topped object (a plate) is pushed from inside: the closed fingers set down on its
        floor and ride against the inside of its leading rim, which holds it from sliding off
        sideways and needs no room behind it; anything else by the open fingers as a fork
        behind its trailing side."""
        sh = self.shape(name)
        R = 0.5 * max(sh.length, sh.width)
        lat = np.array([-d[1], d[0]])
        if hollow:
            xy = np.array(c, dtype=float)
            floor = self.surface_z([xy], sh.top + 0.05)
            z = max(sh.bottom, floor if floor is not None else sh.bottom) + 0.004
            now = (self.eef_mat() @ self._close_local)[:2]
            for closing in (now, lat, d + lat, d - lat, d):  # the post keeps its heading where free
                if np.linalg.norm(closing) > 0.3 and self.gripper_hits(np.array([*xy, z]), closing, pts) == 0:
                    return xy, z, CLOSE, -(R - 0.03), closing
        xy = c - d * (R + 0.04)
        if self.gripper_hits(np.array([*xy, sh.bottom + 0.012]), lat, pts) == 0:
            return xy, sh.bottom + 0.012, OPEN, R + 0.005, lat
        return None

    def push_route(self, name: str, leaf_goal: str, step: float = 0.015):
        """Straight legs (a list of xy waypoints) along which the object can be slid over the
        table into the region without running into anything on the way or at the end: a
        shortest grid path for its footprint circle, with turns penalised."""
        import heapq

        sh = self.shape(name)
        own = self.cloud(self.body_id(name))
        off = sh.center - self.obj_pos(name)[:2]  # footprint centre from the body origin
        r = float(np.linalg.norm(own[:, :2] - sh.center, axis=1).max()) + 0.003
        pts = self.obstacle_points(exclude=(name,))
        low = pts[pts[:, 2] < sh.top + 0.01][:, :2]
        bc, _, half, _, _ = self.region_box(leaf_goal)
        c0 = self.obj_pos(name)[:2]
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

    def push(self, name: str, leaf: GoalLeaf):
        """Slide the object over the table into the region, leg by leg along `push_route`, with
        the fingers behind it (see `push_start`)."""
        cfg = self.cfg
        pts = self.obstacle_points(exclude=(name,))
        hollow = self.hollow(name)
        for _reapproach in range(8):
            if self.leaf_true(leaf):
                return
            route = self.push_route(name, leaf.goal)
            if route is None:
                raise LeafFailed(f"no way to push {name} into {leaf.goal}")
            c = self.obj_pos(name)[:2]
            way = route[0]
            final = len(route) == 1
            if np.linalg.norm(way - c) < 0.01:
                if final:
                    return
                way = route[1]
            d = (way - c) / np.linalg.norm(way - c)
            plan = self.push_start(name, c, d, pts, hollow)
            if plan is None:
                raise LeafFailed(f"no free spot to push {name} from")
            xy, z, grip, back, closing = plan
            yaw = self.yaw_for_closing(closing)
            if grip == CLOSE and self._prev[6] < 0:
                yield from self.hold(8, CLOSE)
            yield from self._approach_from_above(np.array([*xy, z]), yaw, grip)
            moved = [self.obj_pos(name)[:2]]
            for _ in range(250):
                c = self.obj_pos(name)[:2]
                err = way - c
                if np.linalg.norm(err) < 0.006:
                    break
                moved.append(c)
                if len(moved) > 40 and np.linalg.norm(c - moved.pop(0)) < 0.003:
                    break  # stuck: come round again
                d2 = err / np.linalg.norm(err)
                behind = c - d2 * back
                lateral = (self.eef_pos()[:2] - behind) @ np.array([-d2[1], d2[0]])
                if abs(lateral) > 0.025:
                    break  # lost the object: come round again
                # the closed post bears down on the floor as it goes, so as not to ride up the rim
                tgt = np.array([*(behind + d2 * min(0.03, np.linalg.norm(err) + 0.002)), z - (0.015 if grip == CLOSE else 0.0)])
                yield self._action(tgt, yaw, grip, cfg.v_fine)
            yield from self.move(self.eef_pos() - [*(d * 0.03), -0.0], yaw, grip, tol=0.01, max_steps=20)
            yield from self.move(self.eef_pos() + [0, 0, 0.08], yaw, grip, tol=0.015, max_steps=40)

    def pick_place(self, step: Step):
        name = step.target
        if not self.holding(name) and self.pushable(name, step.goal):
            yield from self.push(name, step.leaf)
            return
        if step.leaf.predicate == "in" and (side := self.closed_above(step.goal)) is not None:
            from srwm.labeling.sources import side_entry

            # in through the open side; where no way in is found, the top-down place below
            if (yield from side_entry.pick_place_side(self, step, side)):
                return
        ok = yield from self.pick(name)
        if not ok:
            raise LeafFailed(f"could not grasp {name}")
        yield from self.place(name, step.leaf)

    def closed_above(self, goal: str):
        """The way in (see `side_entry.entry_side`) when region `goal`'s own container covers
        it from above and is open on a side, else None: then the place goes in sideways."""
        from srwm.labeling.sources import side_entry

        return side_entry.entry_side(self, goal)

    # ----------------------------------------------------------------- fixtures
    def _movable_joints(self, joints) -> list[str]:
        import mujoco

        model, _ = geo.raw(self.sim)
        out = []
        for j in joints or ():
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            if jid >= 0 and int(model.jnt_type[jid]) in (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)):
                out.append(j)
        return out

    def _entity_joints(self, entity: str) -> list[str]:
        return self._movable_joints(getattr(self.inner.get_object(entity), "joints", ()))

    def articulated_entity(self, entity: str) -> str | None:
        """The entity whose joints gate access to `entity` (a fixture site): the site itself
        when LIBERO attaches joints to it (a drawer), else its parent fixture when that is
        articulated (a microwave's heating region behind the door), else None (a caddy)."""
        if self._entity_joints(entity):
            return entity
        site = self.inner.object_sites_dict.get(entity)
        parent = getattr(site, "parent_name", None)
        if parent and parent in self.inner.object_states_dict and self._entity_joints(parent):
            return parent
        return None

    def _resolve_implicit(self, steps: list[Step]) -> list[Step]:
        """Bind each implicit open to the articulated part in front of its container;
        drop it where the container has none."""
        out = []
        for st in steps:
            if st.implicit and st.kind == "open":
                ent = self.articulated_entity(st.target)
                if ent is None:
                    continue
                if ent != st.target:
                    if any(s.kind == "open" and not s.implicit and s.target == ent for s in steps):
                        continue
                    st = Step(st.kind, st.leaf, ent, st.goal, implicit=True)
            out.append(st)
        return out

    def articulation(self, entity: str, joints: tuple[str, ...] = ()):
        """(joint name, fixture object) of the articulated part an entity (fixture or site) reads."""
        cands = self._movable_joints(joints) if joints else self._entity_joints(entity)
        if not cands:
            raise LeafFailed(f"no articulated joint for {entity} (joints {tuple(joints)})")
        site = self.inner.object_sites_dict.get(entity)
        parent = site.parent_name if site is not None else entity
        return cands[0], self.inner.get_object(parent)

    def q_goal(self, fixture_obj, state: str, q: float) -> float:
        """Joint value to drive to so that LIBERO reads `state` ('open'|'closed'|'on'|'off')."""
        art = fixture_obj.object_properties["articulation"]
        key = {"open": "default_open_ranges", "closed": "default_close_ranges",
               "on": "default_turnon_ranges", "off": "default_turnoff_ranges"}[state]
        lo, hi = min(art[key]), max(art[key])
        if hi - lo > 0.3:  # wide range: go a safe distance past its near edge
            return lo + 0.35 if q < lo else hi - 0.35 if q > hi else q
        return 0.5 * (lo + hi)

    def _fixture_step(self, st: Step):
        joints = st.leaf.fixture.joints if (st.leaf is not None and st.leaf.fixture is not None) else ()
        jname, fobj = self.articulation(st.target, joints)
        state = {"open": "open", "close": "closed", "turnon": "on", "turnoff": "off"}[st.kind]
        return jname, fobj, state

    def _fixture_done(self, st: Step) -> bool:
        return self._step_satisfied(st)

    def skill_open(self, st: Step):
        yield from self.make_room(st)
        yield from self._actuate(st)

    def make_room(self, st: Step):
        """Before pulling a part out (a drawer), move each object a later step must pick up from
        under the part's path to a free spot on the table: once open, the part would hang over
        it and leave the hand no way down to it (the bowl in front of the cabinet)."""
        import mujoco

        jname, fobj, state = self._fixture_step(st)
        model, _ = geo.raw(self.sim)
        if int(model.jnt_type[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)]) != int(mujoco.mjtJoint.mjJNT_SLIDE):
            return
        q = geo.joint_qpos(self.sim, jname)
        _, axis = geo.joint_axis_world(self.sim, jname)
        part = self._part_cloud(jname)
        shift = axis * (self.q_goal(fobj, state, q) - q)
        swept = np.concatenate([part + f * shift for f in np.linspace(0, 1, 6)])
        z_part = float(part[:, 2].min())
        later = self.steps[self.steps.index(st) + 1:] if st in self.steps else []
        for nxt in later:
            if nxt.kind != "pick_place" or self._step_satisfied(nxt):
                continue
            name = nxt.target
            sh = self.shape(name)
            R = 0.5 * max(sh.length, sh.width)
            if sh.top > z_part or np.linalg.norm(swept[:, :2] - sh.center, axis=1).min() > R + 0.05:
                continue
            spot = self.room_spot(name, swept, R)
            if spot is None:
                self.log.append(f"no free spot to move {name} out from under {st.target}")
                continue
            self.log.append(f"move {name} out from under {st.target}")
            ok = yield from self.pick(name)
            if not ok:
                continue
            origin = spot + (self.obj_pos(name)[:2] - self.shape(name).center)
            yield from self.put_down(name, origin, sh.bottom)

    def room_spot(self, name: str, swept: np.ndarray, R: float):
        """Nearest table spot (footprint centre xy) for object `name` that is clear of the swept
        part by a hand's width and of every other object, on the same table surface; or None."""
        sh = self.shape(name)
        others = self.obstacle_points(exclude=(name,))
        others = others[others[:, 2] < sh.top + 0.12] if len(others) else others
        for r in np.arange(0.04, 0.30, 0.02):
            best = None
            for ang in np.linspace(-np.pi, np.pi, 24, endpoint=False):
                c = sh.center + r * np.array([np.cos(ang), np.sin(ang)])
                if np.linalg.norm(swept[:, :2] - c, axis=1).min() < R + 0.08:
                    continue
                if len(others) and np.linalg.norm(others[:, :2] - c, axis=1).min() < R + 0.04:
                    continue
                z = self.surface_z([c], sh.top + 0.05, skip=(name,))
                if z is None or abs(z - sh.bottom) > 0.01:
                    continue
                d_robot = float(np.linalg.norm(c - np.asarray(self.robot.base_pos)[:2]))
                if best is None or d_robot < best[0]:
                    best = (d_robot, c)
            if best is not None:
                return best[1]
        return None

    def skill_close(self, st: Step):
        yield from self._actuate(st)

    def skill_turnon(self, st: Step):
        yield from self._actuate(st)

    def skill_turnoff(self, st: Step):
        yield from self._actuate(st)

    def _actuate(self, st: Step):
        import mujoco

        jname, fobj, state = self._fixture_step(st)
        model, _ = geo.raw(self.sim)
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
        q = geo.joint_qpos(self.sim, jname)
        qg = self.q_goal(fobj, state, q)
        sgn = 1.0 if qg > q else -1.0
        if int(model.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
            if state == "open":  # pull out by the handle; shutting is a push
                yield from self._pull_slide(st, jname, qg, sgn)
            else:
                yield from self._push_slide(st, jname, qg, sgn)
        else:
            yield from self._sweep_hinge(st, jname, qg, sgn)

    def _part_cloud(self, jname: str) -> np.ndarray:
        b = geo.joint_body(self.sim, jname)
        key = ("part", b)
        if key not in self._clouds:
            self._clouds[key] = geo.BodyCloud(self.sim, b, bodies=[b])
        return self._clouds[key].world(self.sim)

    def _handle(self, jname: str, u: np.ndarray):
        """Centre, thickness along u, of the part's outermost collision geom along u (the handle)."""
        b = geo.joint_body(self.sim, jname)
        key = ("part", b)
        self._part_cloud(jname)
        bc = self._clouds[key]
        best = None
        for g, loc in zip(bc.geoms, bc.local):
            _, data = geo.raw(self.sim)
            w = loc @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            c = w.mean(0)
            if best is None or c @ u > best[0] @ u:
                best = (c, w)
        c, w = best
        pr = w @ u
        return (w.max(0) + w.min(0)) / 2, float(pr.max() - pr.min())

    def _h_open(self) -> float:
        _, data = geo.raw(self.sim)
        g1, g2 = self._pad_geoms
        return float(np.linalg.norm(data.geom_xpos[g1] - data.geom_xpos[g2]) / 2 - 0.004)

    def _approach_from_above(self, p, yaw, grip, exclude_top=None):
        eef = self.eef_pos()
        z_cruise = max(self.cruise_z(eef, p), p[2] + 0.06)
        if eef[2] < z_cruise - 0.02 and np.linalg.norm(eef[:2] - p[:2]) > 0.03:
            yield from self.move([*eef[:2], z_cruise], None, grip, tol=0.02, max_steps=60)
        yield from self.move([*p[:2], z_cruise], yaw, grip, tol=0.01, max_steps=150)
        yield from self.move([*p[:2], p[2] + 0.03], yaw, grip, tol=0.008, max_steps=80)
        yield from self.move(p, yaw, grip, tol=0.005, max_steps=60, v_max=self.cfg.v_fine)

    def _pull_slide(self, st, jname, qg, sgn):
        """Drawer: turn the hand horizontal, pinch the handle bar top-and-bottom, pull, release."""
        anchor, axis = geo.joint_axis_world(self.sim, jname)
        u = sgn * axis
        u[2] = 0
        u /= np.linalg.norm(u)
        hc, t = self._handle(jname, u)
        R = self.frame_for_near(-u, np.array([0, 0, 1.0]))
        if self._gripper_opening() < 0.06:
            yield from self.hold(8, OPEN)
        front = hc + u * 0.12
        eef = self.eef_pos()
        z_cruise = max(self.cruise_z(eef, front), front[2] + 0.05)
        yield from self.move([*eef[:2], max(eef[2], z_cruise)], None, OPEN, tol=0.02, max_steps=60)
        yield from self.move([*front[:2], max(eef[2], z_cruise)], R, OPEN, tol=0.015, rot_tol=0.1, max_steps=150)
        yield from self.move(front, R, OPEN, tol=0.008, rot_tol=0.06, max_steps=100)
        hc, t = self._handle(jname, u)
        yield from self.move(hc - u * 0.004, R, OPEN, tol=0.005, max_steps=80, v_max=self.cfg.v_fine)
        yield from self.hold(self.cfg.grip_steps, CLOSE, R)
        q0 = geo.joint_qpos(self.sim, jname)
        goal = self.eef_pos() + u * (abs(qg - q0) + 0.01)
        yield from self.move(goal, R, CLOSE, tol=0.004, max_steps=150, v_max=self.cfg.v_fine,
                             stop=lambda: sgn * (geo.joint_qpos(self.sim, jname) - qg) > 0)
        yield from self.hold(self.cfg.release_steps, OPEN, R)
        yield from self.move(self.eef_pos() + u * 0.08, R, OPEN, tol=0.015, max_steps=50)
        yield from self.move(self.eef_pos() + [0, 0, 0.08], self._current_yaw_safe(), OPEN, tol=0.02, rot_tol=0.15,
                             max_steps=60)

    def _current_yaw_safe(self) -> float:
        """A top-down yaw close to the current heading (for turning back down)."""
        R = self.eef_mat()
        c = R @ self._close_local
        c[2] = 0
        if np.linalg.norm(c) < 0.3:
            return 0.0
        return _wrap(2 * (np.arctan2(c[1], c[0]) - self._yaw0)) / 2

    def _push_slide(self, st, jname, qg, sgn):
        """Drawer: with the gripper closed and the hand pitched 45 degrees toward the slide (the
        forearm up and back, clear of the cabinet above and of the scene behind), push the front
        in until shut."""
        anchor, axis = geo.joint_axis_world(self.sim, jname)
        u = sgn * axis  # direction the part must move
        u[2] = 0
        u /= np.linalg.norm(u)
        hc, t = self._handle(jname, -u)
        a = u - np.array([0, 0, 1.0])
        R = self.frame_for_near(a / np.linalg.norm(a), np.array([-u[1], u[0], 0.0]))
        if self._prev[6] < 0:
            yield from self.hold(8, CLOSE)
        front = hc - u * 0.08
        eef = self.eef_pos()
        z_cruise = max(self.cruise_z(eef, front), front[2] + 0.05)
        yield from self.move([*eef[:2], max(eef[2], z_cruise)], None, CLOSE, tol=0.02, max_steps=60)
        yield from self.move([*front[:2], max(eef[2], z_cruise)], R, CLOSE, tol=0.015, rot_tol=0.1, max_steps=150)
        yield from self.move(front, R, CLOSE, tol=0.008, rot_tol=0.06, max_steps=100)
        z = front[2]
        for _ in range(250):
            q = geo.joint_qpos(self.sim, jname)
            if sgn * (q - qg) > 0:
                break
            hc, t = self._handle(jname, -u)
            tgt = hc - u * (t / 2 + 0.012) + u * min(0.04, abs(qg - q) + 0.015)
            tgt[2] = z
            yield self._action(tgt, R, CLOSE, self.cfg.v_fine)
        yield from self.move(self.eef_pos() - u * 0.08, R, CLOSE, tol=0.015, max_steps=50)
        yield from self.move(self.eef_pos() + [0, 0, 0.08], self._current_yaw_safe(), CLOSE, tol=0.02,
                             rot_tol=0.15, max_steps=60)

    def _sweep_hinge(self, st, jname, qg, sgn):
        """Door / knob: push the part's trailing face along its arc about the hinge axis."""
        anchor, axis = geo.joint_axis_world(self.sim, jname)
        pts = self._part_cloud(jname)
        rel = pts - anchor
        along = rel @ axis
        radial = rel - along[:, None] * axis
        rad = np.linalg.norm(radial, axis=1)
        zmax = float(pts[:, 2].max())
        hgt = zmax - float(pts[:, 2].min())
        zc = zmax - min(0.03, 0.3 * hgt)
        r = 0.7 * float(rad.max())
        band = pts[(np.abs(rad - r) < 0.025) & (np.abs(pts[:, 2] - zc) < max(0.02, 0.2 * hgt))]
        if len(band) < 3:  # sparse geometry: the points nearest the chosen radius and height
            band = pts[np.argsort(np.abs(rad - r) + np.abs(pts[:, 2] - zc))[:8]]
        tang = np.cross(axis * sgn, band - anchor)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-9
        t_mean = tang.mean(0)
        t_mean /= np.linalg.norm(t_mean)
        trail = band[np.argmin(band @ t_mean)]  # the face the push meets first
        p = trail - t_mean * 0.03
        p[2] = zc
        yaw = self.yaw_for_closing(np.cross([0, 0, 1.0], t_mean)[:2])  # fingers side by side facing the push
        if self._prev[6] < 0:
            yield from self.hold(8, CLOSE)
        yield from self._approach_from_above(p, yaw, CLOSE)
        q0 = geo.joint_qpos(self.sim, jname)
        contact0 = trail - anchor
        lead = min(0.25, 0.03 / max(r, 1e-3))
        for _ in range(250):
            q = geo.joint_qpos(self.sim, jname)
            if sgn * (q - qg) > 0:
                break
            ang = (q - q0) + sgn * lead
            tgt = anchor + _rot(axis, ang) @ contact0
            tgt[2] = zc
            yield self._action(tgt, yaw, CLOSE, self.cfg.v_fine)
        # retreat: back off along the push direction's reverse, then up
        q = geo.joint_qpos(self.sim, jname)
        back = _rot(axis, q - q0) @ t_mean
        yield from self.move(self.eef_pos() - back * 0.04, yaw, CLOSE, tol=0.01, max_steps=30)
        yield from self.move(self.eef_pos() + [0, 0, 0.1], yaw, CLOSE, tol=0.015, max_steps=40)

    # ----------------------------------------------------------------- top level
    def _step_satisfied(self, st: Step) -> bool:
        if st.leaf is not None:
            return self.leaf_true(st.leaf)
        if st.kind == "open":
            jname, fobj = self.articulation(st.target)
            q = geo.joint_qpos(self.sim, jname)
            return self.fixture_is(st.target, "open") and abs(q - self.q_goal(fobj, "open", q)) < 0.03
        return False

    def fixture_is(self, entity: str, state: str) -> bool:
        os_ = self.inner.object_states_dict[entity]
        return bool(os_.is_open() if state == "open" else os_.is_close())

    def scene_speed(self) -> float:
        """Fastest linear speed of any free-floating object (m/s)."""
        import mujoco

        model, data = geo.raw(self.sim)
        v = 0.0
        for j in np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE)):
            a = model.jnt_dofadr[j]
            v = max(v, float(np.linalg.norm(data.qvel[a:a + 3])))
        return v

    def wait_still(self, max_steps: int = 60, v_tol: float = 0.02):
        """Hold still until objects dropped by the init state have come to rest."""
        for _ in range(max_steps):
            if self.scene_speed() < v_tol:
                return
            yield from self.hold(1, self._prev[6])

    def _run(self):
        yield from self.wait_still()
        for st in self.steps:
            self.current = st
            for attempt in range(self.cfg.max_attempts):
                try:
                    if self._step_satisfied(st):
                        break
                    self.log.append(f"start {st.describe()} (attempt {attempt + 1})")
                    fn = self.pick_place if st.kind == "pick_place" else getattr(self, "skill_" + st.kind, None)
                    if fn is None:
                        raise LeafFailed(f"no skill for {st.kind}")
                    yield from fn(st)
                except LeafFailed as e:
                    self.log.append(str(e))
        self.current = None

    def act(self) -> np.ndarray:
        """Next action. After success, `post_success_steps` hold actions, then done -- as LIBERO's
        own demonstrations end, possibly with the object still in the hand: some regions only
        count it as placed while held (the caddy compartment's box starts 3 mm above its floor)."""
        if self.success():
            self._after_success += 1
            if self._after_success > self.cfg.post_success_steps:
                self.done = True
            return self._action(self.eef_pos(), None, self._prev[6], self.cfg.v_fine)
        self._after_success = 0
        try:
            return next(self._gen)
        except StopIteration:
            self.done = True
            self.failed = not self.success()
            return self._action(self.eef_pos(), None, self._prev[6], self.cfg.v_fine)


@dataclass
class Episode:
    actions: np.ndarray
    states: np.ndarray  # (T+1, S) flattened sim state before each action and after the last
    success: bool
    length: int
    log: list[str] = field(default_factory=list)


def run_expert(env, spec: TaskSpec, *, config: ExpertConfig | None = None, max_steps=None,
               record_states=True, on_step=None) -> Episode:
    """Roll the expert from the env's current state until done or max_steps."""
    ex = Expert(env, spec, config)
    max_steps = max_steps or ex.cfg.max_steps
    actions, states = [], []
    inner = ex.inner
    for t in range(max_steps):
        if record_states:
            states.append(inner.sim.get_state().flatten())
        a = ex.act()
        if ex.done:
            if record_states:
                states.pop()
            break
        env.step(a)
        actions.append(a)
        if on_step is not None:
            on_step(t, a)
    if record_states:
        states.append(inner.sim.get_state().flatten())
    return Episode(
        actions=np.array(actions).reshape(-1, 7), states=np.array(states) if record_states else np.zeros((0,)),
        success=ex.success(), length=len(actions), log=ex.log,
    )


def load_spec(bddl_path: str) -> TaskSpec:
    """Parse a BDDL file and resolve its fixture joints (what the expert plans from)."""
    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.fixtures import resolve_fixture_joints

    return resolve_fixture_joints(parse_bddl(bddl_path))


def solve_task(suite: str, task_id: int, init: int = 0, *, max_steps: int | None = None,
               cameras: bool = False):
    """Build the env for a suite task, load official init state `init`, run the expert.

    Returns (env, spec, bddl_path, Episode); the caller closes the env.
    """
    from srwm.labeling.sources.env import make_env, reset_to, task_bddl, task_init_states

    path, _ = task_bddl(suite, task_id)
    spec = load_spec(path)
    env = make_env(path, cameras=cameras)
    reset_to(env, task_init_states(suite, task_id)[init])
    return env, spec, path, run_expert(env, spec, max_steps=max_steps)
