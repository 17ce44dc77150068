"""Rendering and image-space projection for dataset building (additive to labeling/sim).

`make_build_env` is an OffScreenRenderEnv whose `step` renders nothing (no camera
observables): frames are rendered on demand, only at the dataset fps, from a restored
simulator state. `FrameRenderer` turns the current MuJoCo state into one dataset row's
worth of observation: the camera images (rotated 180 degrees, LeRobot's LIBERO
orientation), the 8-D robot state, and the role-binding targets projected from
simulator geometry into each stored image.
"""

from __future__ import annotations

import os

import numpy as np

from srwm.labeling.taskspec import TaskSpec

os.environ.setdefault("MUJOCO_GL", "egl")


def make_build_env(bddl_path: str, image_size: int, cameras, fast_render: bool = True):
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(
        bddl_file_name=bddl_path, camera_heights=image_size, camera_widths=image_size,
        camera_names=list(cameras), use_camera_obs=False, has_offscreen_renderer=True,
        horizon=10**7, ignore_done=True, hard_reset=False,
    )
    env.seed(0)
    env.reset()
    if fast_render:
        disable_shadows_and_reflections(env)
    return env


def disable_shadows_and_reflections(env) -> None:
    """Shadows, reflections and multisampling cost most of a software-EGL frame; no label
    depends on them. Multisampling is fixed when the GL context is made, so it is remade."""
    import mujoco

    sim = env.env.sim
    m = sim.model._model
    m.light_castshadow[:] = 0
    m.mat_reflectance[:] = 0
    ctx = sim._render_context_offscreen
    if ctx is not None and m.vis.quality.offsamples:
        m.vis.quality.offsamples = 0
        ctx.gl_ctx.make_current()
        ctx.con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, ctx.con)


def eef_axis_angle(quat_wxyz: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a MuJoCo (w, x, y, z) quaternion, exactly as robosuite's
    `quat2axisangle` of `robot0_eef_quat` (what LeRobot's LIBERO state holds)."""
    w, v = float(quat_wxyz[0]), np.asarray(quat_wxyz[1:], dtype=np.float64)
    w = float(np.clip(w, -1.0, 1.0))
    s = np.sqrt(max(1.0 - w * w, 0.0))
    if s < 1e-9:
        return np.zeros(3)
    return v / s * 2.0 * np.arccos(w)


def fixture_part_body(model, leaf) -> int:
    """The body the first articulated (slide / hinge) joint of a fixture leaf moves: the
    same rule as `SignalReader` (commit 05a9d71)."""
    for j in leaf.fixture.joints:
        try:
            jt = model.joint(j)
        except KeyError:
            continue
        if int(jt.type[0]) in (2, 3):  # mjJNT_SLIDE, mjJNT_HINGE
            return int(jt.bodyid[0])
    raise ValueError(f"leaf {leaf.index} ({leaf.predicate} {leaf.args}): no articulated joint among "
                     f"{list(leaf.fixture.joints)} in the simulator model")


def _site_corners(model, data, sid: int) -> np.ndarray:
    size = np.asarray(model.site_size[sid], dtype=np.float64)
    if model.site_type[sid] != 6:  # not a box: use the radius on every axis
        size = np.full(3, size[0])
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * size
    return c @ data.site_xmat[sid].reshape(3, 3).T + data.site_xpos[sid]


class FrameRenderer:
    """Per-frame observation of `env` for the dataset (see module docstring).

    Binding targets per goal leaf l (padded to `max_leaves`):
      target: the body the leaf moves or acts on -- for a fixture leaf the part its
      joint moves (drawer, door, knob), the body `SignalReader` reads contact and grasp
      on, while `target_id` stays the fixture entity; goal: the receptacle body or
      region site (none for fixture leaves, whose goal is a joint state).
    Centre = projection of the body origin / site centre; box = bounds of the projected
    collision geometry (or site box) clipped to the image. Masks: centre inside the
    image in front of the camera; box non-empty after clipping. No occlusion test.
    """

    def __init__(self, env, spec: TaskSpec, cameras, image_size: int, max_leaves: int):
        from srwm.labeling.sources.geometry import BodyCloud

        self.env, self.inner = env, env.env
        self.sim = self.inner.sim
        self.spec, self.cameras, self.size, self.L = spec, list(cameras), image_size, max_leaves
        m = self.sim.model._model
        self._m, self._d = m, self.sim.data._data
        names = spec.entity_names()
        robot = self.inner.robots[0]
        self._eef_site = robot.eef_site_id
        self._eef_body = m.body(robot.robot_model.eef_name).id
        self._grip_idx = list(robot._ref_gripper_joint_pos_indexes)
        self.target_id = np.full(max_leaves, -1, dtype=np.int64)
        self.goal_id = np.full(max_leaves, -1, dtype=np.int64)
        self._target, self._goal = [], []  # (kind, ref, cloud)
        for lf in spec.goal_leaves:
            body = lf.fixture.body if lf.fixture else lf.target
            if body not in self.inner.obj_body_id:  # a site key: its owning entity
                body = spec.regions[body].target
            b = fixture_part_body(m, lf) if lf.fixture else self.inner.obj_body_id[body]
            self.target_id[lf.index] = names.index(body) if body in names else -1
            self._target.append(("body", b, BodyCloud(self.sim, b)))
            if lf.kind == "relation":
                g = lf.goal
                if g in self.inner.obj_body_id:
                    gb = self.inner.obj_body_id[g]
                    self._goal.append(("body", gb, BodyCloud(self.sim, gb)))
                    self.goal_id[lf.index] = names.index(g) if g in names else -1
                else:
                    self._goal.append(("site", m.site(g).id, None))
                    owner = spec.regions[g].target if g in spec.regions else None
                    self.goal_id[lf.index] = names.index(owner) if owner in names else -1
            else:
                self._goal.append(None)

    def render(self, camera: str) -> np.ndarray:
        img = self.sim.render(width=self.size, height=self.size, camera_name=camera)
        return np.ascontiguousarray(img[::-1, ::-1])

    def robot_state(self) -> np.ndarray:
        d = self._d
        return np.concatenate([d.site_xpos[self._eef_site], eef_axis_angle(d.xquat[self._eef_body]),
                               d.qpos[self._grip_idx]]).astype(np.float32)

    def _camera_matrix(self, camera: str) -> np.ndarray:
        from robosuite.utils.camera_utils import get_camera_transform_matrix

        return get_camera_transform_matrix(self.sim, camera, self.size, self.size)

    def project(self, M: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> stored-image (x, y) (N, 2), in front of camera (N,)."""
        h = np.c_[pts, np.ones(len(pts))] @ M.T
        z = h[:, 2]
        u, v = h[:, 0] / np.where(np.abs(z) > 1e-9, z, 1e-9), h[:, 1] / np.where(np.abs(z) > 1e-9, z, 1e-9)
        # robosuite's (u, v) index the vertically flipped render; the stored image is the
        # render rotated by 180 degrees, i.e. additionally mirrored left-right
        return np.stack([self.size - u, v], 1), z > 0

    def _entity(self, M, ent):
        kind, ref, cloud = ent
        d = self._d
        if kind == "body":
            centre_w = d.xpos[ref]
            pts = cloud.world(self.sim) if cloud is not None and cloud.geoms else centre_w[None]
        else:
            centre_w = d.site_xpos[ref]
            pts = _site_corners(self._m, d, ref)
        (c,), (c_ok,) = self.project(M, centre_w[None])
        p, front = self.project(M, pts)
        S = self.size
        c_ok = bool(c_ok and 0 <= c[0] <= S and 0 <= c[1] <= S)
        if front.any():
            q = p[front]
            box = np.array([q[:, 0].min(), q[:, 1].min(), q[:, 0].max(), q[:, 1].max()])
            box = np.clip(box, 0, S)
            b_ok = bool(box[2] - box[0] > 0 and box[3] - box[1] > 0)
        else:
            box, b_ok = np.zeros(4), False
        return c, c_ok, box, b_ok

    def bindings(self) -> dict[str, np.ndarray]:
        """label./mask. arrays of the role bindings for the current state, keyed by camera name."""
        L = self.L
        out = {"label.target_id": self.target_id.copy(), "mask.target_id": (self.target_id >= 0).astype(np.float32),
               "label.goal_id": self.goal_id.copy(), "mask.goal_id": (self.goal_id >= 0).astype(np.float32)}
        for cam in self.cameras:
            M = self._camera_matrix(cam)
            key = cam
            for role, ents in (("target", self._target), ("goal", self._goal)):
                cen = np.zeros((L, 2), np.float32); cen_m = np.zeros(L, np.float32)
                box = np.zeros((L, 4), np.float32); box_m = np.zeros(L, np.float32)
                for i, ent in enumerate(ents):
                    if ent is None:
                        continue
                    c, c_ok, b, b_ok = self._entity(M, ent)
                    cen[i], cen_m[i], box[i], box_m[i] = c, c_ok, b, b_ok
                out[f"label.{role}_center.{key}"], out[f"mask.{role}_center.{key}"] = cen, cen_m
                out[f"label.{role}_box.{key}"], out[f"mask.{role}_box.{key}"] = box, box_m
        return out
