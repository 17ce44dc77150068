"""Low-level control of the scripted expert: hand frames, servo moves and holds, and the
one place actions are made (`Control.action`: proportional control with a speed cap and a
slew-rate limit, so actions are smooth and bounded).

LIBERO's 7-D OSC_POSE delta action: `a[:3]` a position delta in units of POS_SCALE m,
`a[3:6]` an axis-angle delta in units of ROT_SCALE rad (world frame, applied on the left),
`a[6]` the gripper (OPEN -1, CLOSE +1). Moves and holds are generators of actions; a move
returns True on arrival (the `yield from` value).
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN, POS_SCALE, ROT_SCALE  # noqa: F401


def rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def axis_angle(R: np.ndarray) -> np.ndarray:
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


def rot(axis: np.ndarray, ang: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


class Control:
    """Mixin of the `Expert`: needs `sim`, `robot`, `cfg`, `cruise_z` (scene) and holds the
    last action `prev` (the slew limit's memory)."""

    # deviation.py reads / sets the last action and makes actions by these names
    @property
    def _prev(self) -> np.ndarray:
        return self.prev

    @_prev.setter
    def _prev(self, a: np.ndarray) -> None:
        self.prev = a

    def _action(self, pos, yaw, grip, v_max) -> np.ndarray:
        return self.action(pos, yaw, grip, v_max)

    def init_frames(self):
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
        self.close_local = R.T @ (c / np.linalg.norm(c))  # closing axis in eef frame
        self.pad_geoms = (g1, g2)
        c0 = self.R_down @ self.close_local
        self.yaw0 = np.arctan2(c0[1], c0[0])
        self._gripper_geoms = set()
        for g in range(model.ngeom):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if name.startswith("gripper0_"):
                self._gripper_geoms.add(g)

    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.robot.eef_site_id])

    def eef_mat(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.robot.eef_site_id]).reshape(3, 3)

    def gripper_opening(self) -> float:
        q = self.sim.data.qpos[self.robot._ref_gripper_joint_pos_indexes]
        return float(abs(q[0]) + abs(q[1]))

    def target_mat(self, yaw) -> np.ndarray:
        if isinstance(yaw, np.ndarray) and yaw.shape == (3, 3):
            return yaw
        return rotz(yaw) @ self.R_down

    def frame_for_near(self, approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
        """`frame_for`, with the closing axis signed (the two grasps are alike) for the smaller
        turn from the current hand orientation, which keeps the wrist off its joint limits."""
        cands = [self.frame_for(approach, closing), self.frame_for(approach, -np.asarray(closing))]
        R = self.eef_mat()
        return min(cands, key=lambda W: float(np.linalg.norm(axis_angle(W @ R.T))))

    def frame_for(self, approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
        """eef orientation whose approach (z) axis is `approach` and fingers close along `closing`."""
        e3 = np.array([0, 0, 1.0])
        cl = self.close_local - e3 * (self.close_local @ e3)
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
        return wrap(2 * (want - self.yaw0)) / 2  # modulo pi, smallest rotation

    def action(self, pos, yaw, grip, v_max) -> np.ndarray:
        cfg = self.cfg
        a = np.zeros(7)
        d = (np.asarray(pos) - self.eef_pos()) / POS_SCALE * cfg.gain
        n = np.linalg.norm(d)
        if n > v_max:
            d *= v_max / n
        a[:3] = d
        if yaw is not None:
            rot = axis_angle(self.target_mat(yaw) @ self.eef_mat().T) / ROT_SCALE * cfg.rot_gain
            rn = np.linalg.norm(rot)
            if rn > cfg.w_max:
                rot *= cfg.w_max / rn
            a[3:6] = rot
        a[6] = grip
        lim = np.array([cfg.slew] * 6 + [2.0])
        a = self.prev + np.clip(a - self.prev, -lim, lim)
        a[:6] = np.clip(a[:6], -1, 1)
        self.prev = a
        return a

    def ori_err(self, yaw) -> float:
        if yaw is None:
            return 0.0
        return float(np.linalg.norm(axis_angle(self.target_mat(yaw) @ self.eef_mat().T)))

    def move(self, pos, yaw=None, grip=None, *, tol=0.006, rot_tol=0.08, max_steps=200,
             v_max=None, stop=None):
        """Servo the eef to pos (and yaw); generator of actions; returns True on arrival."""
        grip = self.prev[6] if grip is None else grip
        v_max = self.cfg.v_max if v_max is None else v_max
        hist = []
        for _ in range(max_steps):
            if stop is not None and stop():
                return True
            p, e = self.eef_pos(), self.ori_err(yaw)
            if np.linalg.norm(np.asarray(pos) - p) < tol and e < rot_tol:
                return True
            hist.append((p, e))
            if len(hist) > self.cfg.stall_steps:  # blocked: no progress in position or orientation
                p0, e0 = hist.pop(0)
                if np.linalg.norm(p - p0) < 0.002 and abs(e - e0) < 0.01:
                    return False
            yield self.action(pos, yaw, grip, v_max)
        return False

    def hold(self, n: int, grip: float, yaw=None):
        p = self.eef_pos()
        for _ in range(n):
            yield self.action(p, yaw, grip, self.cfg.v_fine)

    def approach_from_above(self, p, yaw, grip, exclude_top=None):
        eef = self.eef_pos()
        z_cruise = max(self.cruise_z(eef, p), p[2] + 0.06)
        if eef[2] < z_cruise - 0.02 and np.linalg.norm(eef[:2] - p[:2]) > 0.03:
            yield from self.move([*eef[:2], z_cruise], None, grip, tol=0.02, max_steps=60)
        yield from self.move([*p[:2], z_cruise], yaw, grip, tol=0.01, max_steps=150)
        yield from self.move([*p[:2], p[2] + 0.03], yaw, grip, tol=0.008, max_steps=80)
        yield from self.move(p, yaw, grip, tol=0.005, max_steps=60, v_max=self.cfg.v_fine)

    def current_yaw(self) -> float:
        R = self.eef_mat()
        c = R @ self.close_local
        return wrap(np.arctan2(c[1], c[0]) - self.yaw0)

    def current_yaw_safe(self) -> float:
        """A top-down yaw close to the current heading (for turning back down)."""
        R = self.eef_mat()
        c = R @ self.close_local
        c[2] = 0
        if np.linalg.norm(c) < 0.3:
            return 0.0
        return wrap(2 * (np.arctan2(c[1], c[0]) - self.yaw0)) / 2

