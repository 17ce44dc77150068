"""Privileged scene geometry read from the MuJoCo model (for the scripted expert only).

Collision geometry of a body subtree as a point cloud in world coordinates, plus the
few shape summaries the expert plans with (top height, horizontal principal axes,
extents). The model never sees any of this.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


def raw(sim):
    """(MjModel, MjData) behind a robosuite MjSim."""
    return sim.model._model, sim.data._data


def subtree(model, root: int) -> list[int]:
    out = []
    for b in range(model.nbody):
        p = b
        while p != 0 and p != root:
            p = model.body_parentid[p]
        if p == root:
            out.append(b)
    return out


def geom_local_points(model, g: int) -> np.ndarray | None:
    t, s = mujoco.mjtGeom(int(model.geom_type[g])), model.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        a, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        v = np.asarray(model.mesh_vert[a:a + n], dtype=np.float64)
        if len(v) > 400:  # subsample large meshes; extents barely change
            v = v[:: int(np.ceil(len(v) / 400))]
        return v
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        # a grid over the faces, at most ~1.5 cm apart: a wide wall must read as a wall, not as
        # its corners, when footprints are tested against it
        n = [int(np.clip(np.ceil(2 * h / 0.015) + 1, 2, 15)) for h in s]
        gx, gy, gz = (np.linspace(-1, 1, k) for k in n)
        pts = np.array([[x, y, z] for x in gx for y in gy for z in gz])
        return pts[np.abs(pts).max(1) == 1] * s
    if t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        h = s[1] + (s[0] if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0)
        return np.concatenate([
            np.stack([s[0] * np.cos(ang), s[0] * np.sin(ang), np.full(16, z)], 1) for z in (-h, h)
        ])
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s[0]
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s
    return None


class BodyCloud:
    """Collision-geometry points of a body subtree; `.world(sim)` re-poses them."""

    def __init__(self, sim, body_id: int, *, collision_only: bool = True, bodies=None):
        model, _ = raw(sim)
        bodies = set(subtree(model, body_id) if bodies is None else bodies)
        self.geoms, self.local = [], []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] not in bodies:
                continue
            if collision_only and model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
                continue
            pts = geom_local_points(model, g)
            if pts is not None:
                self.geoms.append(g)
                self.local.append(pts)
        if not self.geoms:  # visual-only asset: fall back to every geom
            if collision_only:
                self.__init__(sim, body_id, collision_only=False, bodies=bodies)

    def world(self, sim) -> np.ndarray:
        _, data = raw(sim)
        out = [
            pts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            for g, pts in zip(self.geoms, self.local)
        ]
        return np.concatenate(out) if out else np.zeros((0, 3))


@dataclass
class Shape:
    center: np.ndarray  # xy centre of the horizontal footprint (principal-axis box centre)
    bottom: float
    top: float
    long_axis: np.ndarray  # unit xy
    short_axis: np.ndarray  # unit xy
    length: float  # extent along long_axis
    width: float  # extent along short_axis

    @property
    def height(self) -> float:
        return self.top - self.bottom


def shape_of(points: np.ndarray) -> Shape:
    xy = points[:, :2]
    c = xy.mean(0)
    cov = np.cov((xy - c).T) if len(xy) > 2 else np.eye(2)
    w, v = np.linalg.eigh(cov)
    long_axis, short_axis = v[:, 1], v[:, 0]
    pl, ps = (xy - c) @ long_axis, (xy - c) @ short_axis
    center = c + long_axis * (pl.max() + pl.min()) / 2 + short_axis * (ps.max() + ps.min()) / 2
    return Shape(
        center=center, bottom=float(points[:, 2].min()), top=float(points[:, 2].max()),
        long_axis=long_axis, short_axis=short_axis,
        length=float(pl.max() - pl.min()), width=float(ps.max() - ps.min()),
    )


def joint_axis_world(sim, joint_name: str) -> tuple[np.ndarray, np.ndarray]:
    """(anchor position, unit axis) of a joint in world coordinates."""
    model, data = raw(sim)
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint_name)
    return data.xanchor[j].copy(), data.xaxis[j].copy()


def joint_qpos(sim, joint_name: str) -> float:
    model, data = raw(sim)
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint_name)
    return float(data.qpos[model.jnt_qposadr[j]])


def joint_body(sim, joint_name: str) -> int:
    model, _ = raw(sim)
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint_name)
    return int(model.jnt_bodyid[j])


def is_slide(sim, joint_name: str) -> bool:
    """The joint slides (a drawer) rather than turns (a door, a knob)."""
    model, _ = raw(sim)
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint_name)
    return int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE)


