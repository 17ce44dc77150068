"""Scene queries of the scripted expert: body point clouds and shapes, what is held or
touched, rays up and down through the scene, heights to cruise at, region boxes, and the
articulated parts (handles) of fixtures. Everything is read from the simulator, privileged;
nothing here moves the robot.
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.taskspec import GoalLeaf


class Scene:
    """Mixin of the `Expert`: needs `sim`, `inner` (the robosuite env), `robot`, `cfg`,
    `clouds` (a cache dict) and `pad_geoms` (control)."""

    def body_id(self, name: str) -> int:
        return self.inner.obj_body_id[name]

    def cloud(self, body: int) -> np.ndarray:
        if body not in self.clouds:
            self.clouds[body] = geo.BodyCloud(self.sim, body)
        return self.clouds[body].world(self.sim)

    def shape(self, name: str) -> geo.Shape:
        return geo.shape_of(self.cloud(self.body_id(name)))

    def obj_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.body_id(name)])

    def leaf_true(self, leaf: GoalLeaf) -> bool:
        return bool(self.inner._eval_predicate([leaf.predicate, *leaf.args]))

    def success(self) -> bool:
        return bool(self.inner._check_success())

    def contacts(self, body_a: int, bodies_b: set[int]) -> bool:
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
                if g in self.pad_geoms and model.geom_bodyid[other] in sa:
                    touched.add(g)
        return len(touched) == 2 and self.gripper_opening() > 0.004

    def touching(self, name: str) -> bool:
        """The object touches anything but the robot."""
        model, _ = geo.raw(self.sim)
        own = set(geo.subtree(model, self.body_id(name)))
        rest = set(range(model.nbody)) - own - self.robot_bodies()
        return self.contacts(self.body_id(name), rest)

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
        skip_b = set(self.robot_bodies())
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

    def robot_bodies(self) -> set[int]:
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
        skip_b = set(self.robot_bodies())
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

    def hollow(self, name: str) -> bool:
        """Open on top (bowl, plate, basket): the middle of the footprint is low."""
        sh = self.shape(name)
        pts = self.cloud(self.body_id(name))
        mid = pts[np.linalg.norm(pts[:, :2] - sh.center, axis=1) < 0.2 * min(sh.length, sh.width) + 0.005]
        return len(mid) == 0 or float(mid[:, 2].max()) < sh.bottom + 0.5 * sh.height

    def scene_speed(self) -> float:
        """Fastest linear speed of any free-floating object (m/s)."""
        import mujoco

        model, data = geo.raw(self.sim)
        v = 0.0
        for j in np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE)):
            a = model.jnt_dofadr[j]
            v = max(v, float(np.linalg.norm(data.qvel[a:a + 3])))
        return v

    def fixture_is(self, entity: str, state: str) -> bool:
        os_ = self.inner.object_states_dict[entity]
        return bool(os_.is_open() if state == "open" else os_.is_close())

    def part_cloud(self, jname: str) -> np.ndarray:
        b = geo.joint_body(self.sim, jname)
        key = ("part", b)
        if key not in self.clouds:
            self.clouds[key] = geo.BodyCloud(self.sim, b, bodies=[b])
        return self.clouds[key].world(self.sim)

    def handle_points(self, jname: str, u: np.ndarray) -> np.ndarray:
        """World points (N, 3) of the part's outermost collision geom along u (the handle)."""
        b = geo.joint_body(self.sim, jname)
        key = ("part", b)
        self.part_cloud(jname)
        bc = self.clouds[key]
        best = None
        for g, loc in zip(bc.geoms, bc.local):
            _, data = geo.raw(self.sim)
            w = loc @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            c = w.mean(0)
            if best is None or c @ u > best[0] @ u:
                best = (c, w)
        return best[1]

    def handle(self, jname: str, u: np.ndarray, w: np.ndarray | None = None):
        """Centre, thickness along u, of the part's outermost collision geom along u (the handle);
        `w` its points when the caller already has them (`handle_points`)."""
        w = self.handle_points(jname, u) if w is None else w
        pr = w @ u
        return (w.max(0) + w.min(0)) / 2, float(pr.max() - pr.min())

