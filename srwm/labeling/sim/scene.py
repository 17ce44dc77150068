"""Scenes that rebuild themselves: what a replay needs beyond `observation.sim_state`.

LIBERO places the fixtures (cabinet, stove, microwave, rack) anew on every
`env.reset()` by writing `sim.model.body_pos / body_quat`, so their poses live in the
MuJoCo *model*, not in the flattened state; and robosuite keeps control state outside
MuJoCo: the Panda gripper's command ramp (`gripper.current_action`, 0.01 a substep),
the OSC goal orientation (kept while an action's rotation part is exactly 0), the OSC
nullspace target (`initial_joint`, the noisy joints of the last reset), the
controller's `new_update` flag (a fresh controller skips its first state update) and
MuJoCo's solver warm start (`qacc_warmstart`). This module captures and restores all
of them, so a stored chunk replays to the next stored state (DESIGN §6, issue 14).

Stored per dataset episode in `meta/srwm_scenes/episode_<i:06d>.npz` (listed as
`scene` in `meta/srwm_episodes.jsonl`):

    model_xml_gz  (n,) uint8       gzip'd `env.sim.model.get_xml()` (LIBERO / robomimic demos
                                   store this XML: `env.reset_from_xml_string` rebuilds the model)
    body_pos      (nbody, 3)       the model's body poses after the episode's reset (fast path:
    body_quat     (nbody, 4)       written into an env built from the same BDDL, no recompile)
    states        (F + 1, S)       flattened sim state at each stored frame and after the last
    ctrl          (F + 1, C)       controller state at the same steps (layout `CTRL_LAYOUT`)
    warmstart     (F + 1, nv)      `sim.data.qacc_warmstart` at the same steps
    info          JSON string      bddl file name, placement, seed / init index, ...

Replay tolerance: restoring frame t and executing its `action.substeps` lands on the
stored state of frame t + 1 to within `REPLAY_TOL` = 1e-6 (max abs qpos difference, m /
rad) on >= 99% of transitions; MuJoCo's Newton solver stops at its own tolerance, so
bit-exactness is not promised once contacts change.

    capture_scene(env) -> dict          model XML and body poses of the current reset
    body_poses_from_xml(env, xml)       the same from a demo's saved `model_file`
    capture_replay(env) -> (ctrl, warm) controller state + warm start before the next action
    as_stored(action), ReplayCapture    an action as the dataset stores it; an env proxy that captures them
    save_scene / load_episode_scene(dataset_root, episode_index) -> Scene
    apply_scene(env, scene)             write the scene's model into env (same BDDL)
    restore_frame(env, scene, frame)    scene + state + controller state of a stored frame
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srwm.atomic import atomic_path
from srwm.labeling.sim.env import unwrap_env
REPLAY_TOL = 1e-6
SCENE_DIR = "srwm_scenes"
# controller state vector: gripper.current_action (2), OSC goal_ori row-major (9), OSC initial_joint (7)
CTRL_LAYOUT = (("gripper_current_action", 2), ("goal_ori", 9), ("initial_joint", 7))
CTRL_DIM = sum(n for _, n in CTRL_LAYOUT)


@dataclass
class Scene:
    """One dataset episode's scene and per-frame replay state (see module docstring)."""

    episode_index: int
    model_xml: str
    body_pos: np.ndarray  # (nbody, 3)
    body_quat: np.ndarray  # (nbody, 4)
    states: np.ndarray  # (F + 1, S)
    ctrl: np.ndarray | None  # (F + 1, CTRL_DIM); None: not recorded (replayed HDF5 states)
    warmstart: np.ndarray | None  # (F + 1, nv)
    info: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return len(self.states) - 1


def body_poses(env) -> tuple[np.ndarray, np.ndarray]:
    """(body_pos (nbody, 3), body_quat (nbody, 4)) float64 copies: the fixtures' poses of the
    env's current reset, which the flattened state does not hold (`set_model_scene` writes them back)."""
    m = unwrap_env(env).sim.model
    return np.array(m.body_pos, dtype=np.float64), np.array(m.body_quat, dtype=np.float64)


def capture_scene(env) -> dict:
    """The model-side scene of the env's current reset: XML and body poses."""
    pos, quat = body_poses(env)
    return dict(model_xml=unwrap_env(env).sim.model.get_xml(), body_pos=pos, body_quat=quat)


def capture_replay(env) -> tuple[np.ndarray, np.ndarray]:
    """(ctrl (CTRL_DIM,), warmstart (nv,)) as they are before the next action."""
    inner = unwrap_env(env)
    robot = inner.robots[0]
    c = robot.controller
    g = getattr(robot.gripper, "current_action", None)
    g = np.zeros(2) if g is None else np.asarray(g, dtype=np.float64).reshape(-1)[:2]
    ctrl = np.concatenate([g, np.asarray(c.goal_ori, np.float64).reshape(9),
                           np.asarray(c.initial_joint, np.float64).reshape(7)])
    return ctrl, np.array(inner.sim.data.qacc_warmstart, dtype=np.float64)


def as_stored(action: np.ndarray) -> np.ndarray:
    """The action rounded to float32 (the dataset's `action.substeps` dtype), as float64.
    Sources execute exactly what is stored: a float64 action differs from its stored copy by
    ~1e-8, enough to move a contact-rich replay by 1e-4."""
    return np.asarray(action, dtype=np.float32).astype(np.float64)


class ReplayCapture:
    """Env proxy base for a source that steps the env: attribute access goes to the env, and `capture()`
    keeps the controller state and warm start before the next action (`capture_replay`) in `ctrl` /
    `warm`; with the actions executed `as_stored`, they replay the episode exactly."""

    def __init__(self, env):
        self._env = env
        self.ctrl: list[np.ndarray] = []
        self.warm: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def capture(self) -> np.ndarray:
        c, w = capture_replay(self._env)
        self.ctrl.append(c)
        self.warm.append(w)
        return c


def set_replay(env, ctrl: np.ndarray | None, warmstart: np.ndarray | None) -> None:
    """Write a captured controller state (and warm start) back; the state must be set first."""
    inner = unwrap_env(env)
    robot = inner.robots[0]
    c = robot.controller
    if warmstart is not None:
        inner.sim.data.qacc_warmstart[:] = warmstart
    if ctrl is not None:
        ctrl = np.asarray(ctrl, dtype=np.float64)
        robot.gripper.current_action = ctrl[0:2].copy()
        c.goal_ori = ctrl[2:11].reshape(3, 3).copy()
        c.initial_joint = ctrl[11:18].copy()
    c.new_update = True  # a fresh controller would skip its first update and act on stale pose


def set_model_scene(env, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
    """Write body poses into an env built from the same BDDL (same model structure)."""
    m = unwrap_env(env).sim.model
    if m.body_pos.shape != np.shape(body_pos):
        raise ValueError(f"scene has {len(body_pos)} bodies, the env's model {m.nbody}: not the same task")
    m.body_pos[:] = body_pos
    m.body_quat[:] = body_quat


def body_poses_from_xml(env, xml: str) -> dict:
    """Body poses of a saved model XML (LIBERO / robomimic demos' `model_file`) written into a
    copy of env's own: every named body of the XML that the model has gets the XML's `pos`
    and `quat` (MuJoCo's defaults where absent). Reading the poses, not recompiling, keeps
    a demo recorded on another machine (other asset paths) usable. MuJoCo writes ~7
    significant digits, so poses agree to ~1e-6 m (the stored body_pos arrays are exact).
    -> dict(model_xml, body_pos, body_quat) as `capture_scene` returns."""
    import xml.etree.ElementTree as ET

    m = unwrap_env(env).sim.model
    pos, quat = np.array(m.body_pos, np.float64), np.array(m.body_quat, np.float64)
    names = {m.body(i).name: i for i in range(m.nbody)}
    for b in ET.fromstring(xml).iter("body"):
        i = names.get(b.get("name"))
        if i is None or any(b.get(k) is not None for k in ("euler", "axisangle", "xyaxes", "zaxis")):
            continue
        pos[i] = np.array((b.get("pos") or "0 0 0").split(), np.float64)
        quat[i] = np.array((b.get("quat") or "1 0 0 0").split(), np.float64)
    return dict(model_xml=xml, body_pos=pos, body_quat=quat / np.linalg.norm(quat, axis=1, keepdims=True))


def apply_scene(env, scene: Scene) -> None:
    """Make env's model the scene's: body poses in place when the model matches (fast,
    exact: LIBERO's reset changes only these), else `reset_from_xml_string` (a recompile)."""
    m = unwrap_env(env).sim.model
    if m.body_pos.shape == scene.body_pos.shape:
        set_model_scene(env, scene.body_pos, scene.body_quat)
    else:
        unwrap_env(env).reset_from_xml_string(scene.model_xml)
    unwrap_env(env).sim.forward()


def restore_state(env, state: np.ndarray, ctrl: np.ndarray | None = None,
                  warmstart: np.ndarray | None = None) -> None:
    """Set a flattened MuJoCo state plus the controller state captured with it."""
    sim = unwrap_env(env).sim
    sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
    if warmstart is not None:
        sim.data.qacc_warmstart[:] = warmstart
    sim.forward()
    set_replay(env, ctrl, warmstart)


def restore_frame(env, scene: Scene, frame: int, state: np.ndarray | None = None,
                  apply: bool = True) -> None:
    """Restore stored frame `frame` of `scene` into env (built from the scene's BDDL).

    state: the frame's sim state when the caller has it (e.g. `observation.sim_state[:len]`
    of a training window); default the scene's own copy. apply=False skips writing the
    model (the caller already applied this scene)."""
    if not 0 <= frame <= scene.frames:
        raise IndexError(f"episode {scene.episode_index}: frame {frame} outside 0..{scene.frames}")
    if apply:
        apply_scene(env, scene)
    s = scene.states[frame] if state is None else state
    restore_state(env, s, None if scene.ctrl is None else scene.ctrl[frame],
                  None if scene.warmstart is None else scene.warmstart[frame])


def scene_path(dataset_root: str | Path, episode_index: int) -> Path:
    return Path(dataset_root) / "meta" / SCENE_DIR / f"episode_{episode_index:06d}.npz"


def save_scene(path: Path, model: dict, states: np.ndarray, ctrl, warmstart, info: dict) -> None:
    """Atomic write of one episode's scene file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(model_xml_gz=np.frombuffer(gzip.compress(model["model_xml"].encode(), 6, mtime=0), np.uint8),
                  body_pos=model["body_pos"], body_quat=model["body_quat"],
                  states=np.asarray(states, np.float64), info=np.array(json.dumps(info)))
    if ctrl is not None:
        arrays["ctrl"] = np.asarray(ctrl, np.float64)
    if warmstart is not None:
        arrays["warmstart"] = np.asarray(warmstart, np.float64)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def read_scene(path: str | Path, episode_index: int = -1) -> Scene:
    with np.load(path) as z:
        return Scene(episode_index=episode_index,
                     model_xml=gzip.decompress(z["model_xml_gz"].tobytes()).decode(),
                     body_pos=z["body_pos"], body_quat=z["body_quat"], states=z["states"],
                     ctrl=z["ctrl"] if "ctrl" in z.files else None,
                     warmstart=z["warmstart"] if "warmstart" in z.files else None,
                     info=json.loads(str(z["info"])))


def load_episode_scene(dataset_root: str | Path, episode_index: int) -> Scene:
    """The scene of dataset episode `episode_index` of a built dataset."""
    p = scene_path(dataset_root, episode_index)
    if not p.is_file():
        raise FileNotFoundError(f"{dataset_root}: no scene for episode {episode_index} ({p} missing; "
                                "datasets built before schema 1.2 carry none)")
    return read_scene(p, episode_index)


def make_scene_env(dataset_root: str | Path, scene: Scene, render: bool = False, image_size: int = 64,
                   cameras=("agentview", "robot0_eye_in_hand")):
    """An env for the scene's task (its BDDL resolved from the dataset's task metadata),
    with the scene applied. Physics only unless render=True."""
    from srwm.labeling.sim.env import make_env

    bddl = scene.info.get("bddl_path")
    if not bddl or not Path(bddl).is_file():
        from srwm.labeling.sim.env import task_ref

        suite, tid = scene.info.get("suite"), scene.info.get("task_id")
        if suite is None:
            raise FileNotFoundError(f"{dataset_root}: episode {scene.episode_index}: BDDL {bddl!r} not found")
        bddl = task_ref(suite, tid).bddl_path
    env = make_env(bddl, camera_size=image_size, render=render, cameras=cameras)
    apply_scene(env, scene)
    return env


__all__ = ["Scene", "REPLAY_TOL", "CTRL_LAYOUT", "CTRL_DIM", "capture_scene", "body_poses_from_xml", "capture_replay",
           "as_stored", "ReplayCapture", "set_replay", "set_model_scene", "apply_scene", "restore_state",
           "restore_frame", "scene_path", "save_scene", "read_scene", "load_episode_scene", "make_scene_env"]
