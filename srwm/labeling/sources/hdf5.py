"""LIBERO / robomimic demonstration HDF5: read, replay stored states, write.

Layout (what LIBERO's released demos use, and what the expert exports)::

    data/                       attrs: env_args (JSON), problem_info (JSON), bddl_file_name,
                                       bddl_file_content, num_demos, total, [srwm_*]
    data/demo_<i>/              attrs: num_samples, model_file (MJCF XML, optional), init_state,
                                       [pool, source_episode, ...]
    data/demo_<i>/actions       (T, 7)  OSC_POSE delta actions
    data/demo_<i>/states        (T, S)  flattened MuJoCo state before each action
    data/demo_<i>/obs/<key>     (T, ...) optional observations (ee_pos, gripper_states, images)
    data/demo_<i>/rewards, dones (T,)

Replay restores the stored `states` frame by frame (not the actions, which drift under
re-simulation). A truncated or malformed file raises `DemoFormatError` naming the file
and the missing or inconsistent key.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srwm.labeling.sim.env import unwrap_env

class DemoFormatError(ValueError):
    """A demo file that does not follow the robomimic/LIBERO layout."""

    def __init__(self, path, key: str, why: str):
        super().__init__(f"{path}: {key}: {why}")
        self.path, self.key, self.why = str(path), key, why


@dataclass
class DemoEpisode:
    name: str  # "demo_<i>"
    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T, S)
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)  # model_file, init_state, pool, source_episode, ...

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class DemoFile:
    path: str
    episodes: list[DemoEpisode]
    bddl_file_content: str | None
    bddl_file_name: str | None
    env_args: dict
    problem_info: dict
    attrs: dict = field(default_factory=dict)


def _demo_index(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else 1 << 30


def _attr_str(v):
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray) and v.dtype.kind in "SO":
        return _attr_str(v.item())
    return v


def _json_attr(path, attrs, key):
    if key not in attrs:
        return {}
    try:
        return json.loads(_attr_str(attrs[key]))
    except (TypeError, ValueError) as e:
        raise DemoFormatError(path, f"data.attrs[{key!r}]", f"not valid JSON ({e})") from None


def read_demo_file(path: str | Path, *, load_obs: bool = True, obs_keys=None) -> DemoFile:
    """Read every demo of a robomimic-layout HDF5 file (validated)."""
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DemoFormatError(path, "<file>", f"cannot be opened as HDF5 ({e})") from None
    with f:
        if "data" not in f:
            raise DemoFormatError(path, "data", "missing group (not a robomimic/LIBERO demo file)")
        data = f["data"]
        attrs = {k: _attr_str(v) for k, v in data.attrs.items()}
        names = sorted((k for k in data.keys() if k.startswith("demo_")), key=_demo_index)
        if not names:
            raise DemoFormatError(path, "data/demo_*", "no demo groups")
        episodes = []
        for name in names:
            g = data[name]
            for key in ("actions", "states"):
                if key not in g:
                    raise DemoFormatError(path, f"data/{name}/{key}", "missing dataset")
            try:
                actions = np.asarray(g["actions"][()], dtype=np.float64)
                states = np.asarray(g["states"][()], dtype=np.float64)
            except (OSError, KeyError) as e:
                raise DemoFormatError(path, f"data/{name}", f"unreadable (truncated file?) ({e})") from None
            if actions.ndim != 2 or actions.shape[1] != 7:
                raise DemoFormatError(path, f"data/{name}/actions", f"shape {actions.shape}, expected (T, 7)")
            if states.ndim != 2 or states.shape[0] != actions.shape[0]:
                raise DemoFormatError(
                    path, f"data/{name}/states",
                    f"shape {states.shape} does not match actions {actions.shape} (T, S)")
            ep_attrs = {k: _attr_str(v) for k, v in g.attrs.items()}
            if "num_samples" in ep_attrs and int(ep_attrs["num_samples"]) != actions.shape[0]:
                raise DemoFormatError(path, f"data/{name}.attrs['num_samples']",
                                      f"{ep_attrs['num_samples']} != {actions.shape[0]} stored frames")
            obs = {}
            if load_obs and "obs" in g:
                for k in g["obs"].keys():
                    if obs_keys is None or k in obs_keys:
                        obs[k] = np.asarray(g["obs"][k][()])
            episodes.append(DemoEpisode(name, actions, states, obs, ep_attrs))
        return DemoFile(
            path=str(path), episodes=episodes,
            bddl_file_content=attrs.get("bddl_file_content"),
            bddl_file_name=attrs.get("bddl_file_name"),
            env_args=_json_attr(path, attrs, "env_args"),
            problem_info=_json_attr(path, attrs, "problem_info"),
            attrs=attrs,
        )


def write_demo_file(path: str | Path, episodes: list[DemoEpisode], *, bddl_path: str,
                    env_args: dict | None = None, problem_info: dict | None = None,
                    extra_attrs: dict | None = None) -> Path:
    """Write episodes in the LIBERO/robomimic layout (what `read_demo_file` reads)."""
    import h5py

    path = Path(path)
    bddl_text = Path(bddl_path).read_text()
    env_args = env_args or {
        "type": 1, "env_name": "srwm_expert",
        "env_kwargs": {"bddl_file_name": str(bddl_path), "controller": "OSC_POSE", "control_freq": 20,
                       "robots": ["Panda"]},
    }
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["problem_info"] = json.dumps(problem_info or {})
        data.attrs["bddl_file_name"] = str(bddl_path)
        data.attrs["bddl_file_content"] = bddl_text
        total = 0
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            T = ep.length
            g.create_dataset("actions", data=np.asarray(ep.actions, dtype=np.float64))
            g.create_dataset("states", data=np.asarray(ep.states[:T], dtype=np.float64))
            rewards = np.zeros(T)
            dones = np.zeros(T, dtype=np.uint8)
            if ep.attrs.get("success"):
                rewards[-1], dones[-1] = 1.0, 1
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=dones)
            og = g.create_group("obs")
            for k, v in ep.obs.items():
                og.create_dataset(k, data=np.asarray(v)[:T])
            g.attrs["num_samples"] = T
            if T:
                g.attrs["init_state"] = np.asarray(ep.states[0], dtype=np.float64)
            for k, v in ep.attrs.items():
                if v is None:
                    continue
                g.attrs[k] = v if isinstance(v, (str, int, float, bool, np.ndarray)) else json.dumps(v)
            total += T
        data.attrs["num_demos"] = len(episodes)
        data.attrs["total"] = total
        for k, v in (extra_attrs or {}).items():
            data.attrs[k] = v
    return path


def replay_states(env, states: np.ndarray, on_frame=None):
    """Restore each stored state (no stepping); `on_frame(t)` is called after each forward.

    Yields t for each frame, so callers can read signals / render in between.
    """
    sim = unwrap_env(env).sim
    for t, s in enumerate(np.asarray(states, dtype=np.float64)):
        sim.set_state_from_flattened(s)
        sim.forward()
        if on_frame is not None:
            on_frame(t)
        yield t


def episode_from_expert(ep, name: str = "demo_0", **attrs) -> DemoEpisode:
    """Wrap an `expert.Episode` (states include the final post-action state) for export."""
    T = ep.length
    return DemoEpisode(name=name, actions=np.asarray(ep.actions), states=np.asarray(ep.states[:T]),
                       attrs={"success": bool(ep.success), **attrs})


__all__ = ["DemoFormatError", "DemoEpisode", "DemoFile", "read_demo_file", "write_demo_file",
           "replay_states", "episode_from_expert"]
