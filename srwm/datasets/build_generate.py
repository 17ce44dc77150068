"""Stage 1 of a build (``writer.build_dataset``): one task's episodes generated into the staging cache.

The source steps the physics, the labels are computed at the 20 Hz control rate from the stored
states, the cameras are rendered only at the dataset fps from restored states, and hard negatives
are executed from stored states in their own episode's scene. Each episode lands atomically in
``cache/`` as one .npz, each task's negatives as one .parquet, so ``--resume`` reuses them. A failed
or raising source episode is retried under the next seed and recorded, never kept as a positive.
"""

from __future__ import annotations

import gzip
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from srwm.atomic import atomic_path
from srwm.datasets import schema
from srwm.datasets.build_plan import EpisodeJob, TaskJob, _load_init_states
from srwm.datasets.manifest import RETRY_SEED_STRIDE, Manifest
from srwm.datasets.sources import SourceWindow, make_source
from srwm.labeling.events import EpisodeSignals, label_episode
from srwm.labeling.negatives import make_task_negatives, write_table
from srwm.labeling.negatives_nearmiss import near_miss_record
from srwm.labeling.sim.env import set_state
from srwm.labeling.sim.render import FrameRenderer, make_build_env
from srwm.labeling.sim.scene import set_model_scene
from srwm.labeling.sim.signals import SignalReader
from srwm.labeling.sources.expert import ExpertConfig

os.environ.setdefault("MUJOCO_GL", "egl")


def _per_leaf(a: np.ndarray, L: int, fill=0) -> np.ndarray:
    out = np.full((a.shape[0], schema.MAX_LEAVES), fill, dtype=a.dtype)
    out[:, :L] = a
    return out


# transition labels: a frame's value covers every control step since the previous frame,
# so an event at an odd control step is not lost -> (aggregate of values, of masks)
_AGGREGATED = {"establish": (np.any, np.all), "phase_valid": (np.all, np.all)}


def frame_labels(labels, idx: np.ndarray, L: int) -> dict[str, np.ndarray]:
    """EpisodeLabels at control rate -> `label.*` / `mask.*` rows of the frames `idx`.

    States are sampled at the frames; transition labels (`_AGGREGATED`) are aggregated over
    the control steps (previous frame, this frame]: `establish` holds if the leaf was
    established at any of them, `phase_valid` only if every phase change among them is legal.
    A frame's aggregated value is defined where every step's is.
    """
    arr = labels.arrays()
    out = {}
    prev = np.r_[idx[0] - 1, idx[:-1]] if len(idx) else idx
    for name, (dtype, per_leaf) in schema.EVENT_LABELS.items():
        full = arr[name]
        mk_full = arr.get(f"{name}_mask")
        mk_full = np.ones_like(full, dtype=bool) if mk_full is None else mk_full.astype(bool)
        if name in _AGGREGATED and len(idx) > 1:
            agg_v, agg_m = _AGGREGATED[name]
            v = np.stack([agg_v(full[max(a + 1, 0):b + 1], axis=0) for a, b in zip(prev, idx)])
            mk = np.stack([agg_m(mk_full[max(a + 1, 0):b + 1], axis=0) for a, b in zip(prev, idx)])
        else:
            v, mk = full[idx], mk_full[idx]
        if per_leaf:
            v, mk = _per_leaf(v, L), _per_leaf(mk.astype(bool), L, False)
        else:
            v, mk = v[:, None], mk[:, None]
        out[f"label.{name}"] = v.astype(dtype)
        out[f"mask.{name}"] = mk.astype(np.float32)
    return out


def generate_episode(env, reader, renderer, spec, source_ep, m: Manifest) -> dict[str, np.ndarray]:
    """One source episode -> frame arrays keyed by feature name (+ control-rate arrays)."""
    states, actions = source_ep.states, source_ep.actions
    if source_ep.scene is not None:  # label and render in the episode's own scene
        set_model_scene(env, source_ep.scene["body_pos"], source_ep.scene["body_quat"])
    frames_sig = []
    for s in states:
        set_state(env, s)
        frames_sig.append(reader.read())
    sig = EpisodeSignals.stack(frames_sig)
    labels = label_episode(spec, sig)
    stride = m.stride
    F = len(actions) // stride
    idx = np.arange(F) * stride
    out = frame_labels(labels, idx, spec.n_leaves)
    rest = np.stack([getattr(f, "fixture_rest", np.zeros(spec.n_leaves, bool)) for f in frames_sig])
    out["label.fixture_rest"] = _per_leaf(rest[idx], spec.n_leaves).astype(np.float32) if F else \
        np.zeros((0, schema.MAX_LEAVES), np.float32)
    out["mask.fixture_rest"] = out["mask.fixture_state"].copy()
    cams = {c: [] for c in m.cameras}
    robot, binds = [], []
    for t in idx:
        set_state(env, states[t])
        for c in m.cameras:
            cams[c].append(renderer.render(c))
        robot.append(renderer.robot_state())
        binds.append(renderer.bindings())
    for c in m.cameras:
        out[f"observation.images.{schema.CAMERA_KEYS[c]}"] = np.stack(cams[c]) if F else \
            np.zeros((0, m.image_size, m.image_size, 3), np.uint8)
    out["observation.state"] = np.stack(robot).astype(np.float32) if F else np.zeros((0, 8), np.float32)
    out["action"] = actions[idx].astype(np.float32)
    out["action.substeps"] = actions[: F * stride].reshape(F, stride, 7).astype(np.float32)
    for k in (binds[0] if binds else {}):
        out[k] = np.stack([b[k] for b in binds])
    out["ctrl.states"] = states
    out["ctrl.actions"] = actions
    if source_ep.gripper is not None:
        out["ctrl.gripper"] = source_ep.gripper
    if source_ep.ctrl is not None:
        out["ctrl.ctrl"], out["ctrl.warm"] = source_ep.ctrl, source_ep.warmstart
    if source_ep.scene is not None:
        out["scene.xml_gz"] = np.frombuffer(gzip.compress(source_ep.scene["model_xml"].encode(), 6, mtime=0), np.uint8)
        out["scene.body_pos"], out["scene.body_quat"] = source_ep.scene["body_pos"], source_ep.scene["body_quat"]
    for k, v in vars(sig).items():
        if v is not None:
            out[f"sig.{k}"] = v
    return out


def _atomic_savez(path: Path, arrays: dict) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def episode_windows(sep, stride: int) -> list[dict]:
    """The source episode's provenance windows on the dataset's frame grid.

    A window of control steps [s, e) holds the frames f with floor(s / stride) <= f and
    (f + 1) * stride <= e: every substep of its frames ends inside the window, and
    adjacent windows stay adjacent on the frame grid (when s is not a frame step, the
    window's first frame starts at the step before s)."""
    T = sep.length
    F = T // stride
    src = sep.windows
    if src is None:
        src = [SourceWindow(sep.pool, str(sep.info.get("source_episode", "")), 0, T)]
    out = []
    for w in src:
        fs, fe = w.start // stride, min(w.end // stride, F)
        fe = max(fe, fs)
        # positive actions: none in an injected deviation; a repair window's start at its
        # suffix (the frames before are context: prefix tail, deviation, violation)
        if w.pool == "deviation":
            ps = fe
        elif w.info.get("suffix_start") is not None:
            ps = min(max(fs, -(-int(w.info["suffix_start"]) // stride)), fe)
        else:
            ps = fs
        out.append(dict(pool=w.pool, source_episode=w.source_episode, step_start=int(w.start),
                        step_end=int(w.end), frame_start=int(fs), frame_end=int(fe), positive_frame_start=int(ps),
                        **{k: (None if v is None else int(v)) for k, v in w.info.items()}))
    return out


MIN_WINDOW_FRAMES = 2


def _run_source(m: Manifest, sources: dict, env, spec, init_states, e: EpisodeJob):
    """One source episode of `e`, retried under the next seeds while it fails (sampled
    placements, `require_success`). Any exception of the source (an expert skill failure,
    an unsupported leaf) ends that attempt as a failure with its reason.
    -> (SourceEpisode or None, the job actually run, [failure records])."""
    from dataclasses import replace

    tries = 1 + (m.episodes.max_retries if e.placement == "sampled" and m.require_success else 0)
    failures = []
    for r in range(tries):
        job = e if r == 0 else replace(e, placement_seed=e.placement_seed + RETRY_SEED_STRIDE * r, attempt=r)
        init = None if init_states is None or job.init_index is None or job.placement == "demo" \
            else init_states[job.init_index]
        try:
            sep = next(iter(sources[job.source].episodes(env, spec, init, job)))
        except Exception as ex:  # noqa: BLE001 -- the reason is recorded, the build goes on
            sep, reason = None, f"{type(ex).__name__}: {ex}"
        else:
            reason = None if sep.success else (sep.info.get("failure") or "source episode failed (task not solved)")
        if reason is None or (not m.require_success and sep is not None):
            return sep, job, failures
        failures.append(dict(attempt=r, placement_seed=job.placement_seed, init_index=job.init_index,
                             reason=reason))
        if sep is not None and "handover" in sep.info:  # a policy rollout the expert could not finish
            failures[-1]["handover"] = sep.info["handover"]
    return None, job, failures


def _negative_windows(wins: list[dict], stride: int) -> list[tuple[int, int, int]]:
    """Windows where negative anchors and positive chunks may lie (control steps): no
    injected deviation; a repair window from its suffix start."""
    out = []
    for wi, w in enumerate(wins):
        if w["pool"] == "deviation" or w["frame_end"] - w["frame_start"] < MIN_WINDOW_FRAMES:
            continue
        start = max(w["step_start"], w["positive_frame_start"] * stride)
        out.append((wi, start, w["step_end"]))
    return out


def generate_task(m: Manifest, job: TaskJob, cache: Path, progress=None, policy=None) -> None:
    """All episodes of one task, then its negatives; skips what `cache` already holds. `policy`: the
    policy driver of a `policy_rollout` manifest (``sources.make_source``)."""
    ep_paths = [cache / f"episode_{e.index:06d}.npz" for e in job.episodes]
    neg_path = cache / f"negatives_task_{job.task_index:04d}.parquet"
    todo = [(e, p) for e, p in zip(job.episodes, ep_paths) if not p.exists()]
    if not todo and neg_path.exists():
        if progress:
            progress(len(job.episodes))
        return
    spec = job.spec
    init_states = _load_init_states(job.init_states_path) if job.init_states_path else None
    env = make_build_env(job.bddl_path, m.image_size, m.cameras, m.fast_render)
    try:
        sources = {k: make_source(m, k, policy=policy, task=job) for k in {e.source for e in job.episodes}}
        reader = SignalReader(env, spec)
        renderer = FrameRenderer(env, spec, m.cameras, m.image_size, schema.MAX_LEAVES)
        if progress:
            progress(len(job.episodes) - len(todo))
        for e, p in todo:
            t0 = time.time()
            sep, run, failures = _run_source(m, sources, env, spec, init_states, e)
            meta = dict(episode=asdict(run), task_index=job.task_index, suite=job.suite, task_id=job.task_id,
                        language=job.language, task_language=job.language, bddl_language=job.bddl_language,
                        bddl_path=job.bddl_path, retries=run.attempt, failures=failures,  # attempts after the first
                        success=bool(sep is not None and sep.success))
            if sep is None:
                meta.update(dropped=failures[-1]["reason"] if failures else "no source episode", pool=run.source,
                            steps=0, source_info={}, windows=[])
                arrays = {}
            else:
                meta.update(pool=sep.pool, steps=sep.length, source_info=sep.info,
                            windows=episode_windows(sep, m.stride))
                arrays = generate_episode(env, reader, renderer, spec, sep, m)
            meta["seconds"] = round(time.time() - t0, 2)
            arrays["meta"] = np.array(json.dumps(meta, default=_json_default))
            _atomic_savez(p, arrays)
            if progress:
                progress(1)
        if not neg_path.exists():
            eps = []
            for e, p in zip(job.episodes, ep_paths):
                with np.load(p) as z:
                    if "ctrl.states" not in z:
                        continue
                    meta = json.loads(str(z["meta"]))
                    wins = meta["windows"]
                    eps.append(dict(index=e.index, seed=e.seed, states=z["ctrl.states"], actions=z["ctrl.actions"],
                                    gripper=z["ctrl.gripper"] if "ctrl.gripper" in z else None,
                                    ctrl=z["ctrl.ctrl"] if "ctrl.ctrl" in z else None,
                                    warm=z["ctrl.warm"] if "ctrl.warm" in z else None,
                                    scene=dict(body_pos=z["scene.body_pos"], body_quat=z["scene.body_quat"])
                                    if "scene.body_pos" in z else None,
                                    signals={k[4:]: z[k] for k in z.files if k.startswith("sig.")},
                                    windows=_negative_windows(wins, m.stride),
                                    near_miss=near_miss_record(meta, f"{p} (episode {e.index})")
                                    if "near_miss" in m.negatives.types else None))
            rows = make_task_negatives(env, spec, eps, m.negatives, m.stride, m.seed + job.task_index,
                                       reader=reader, expert_config=ExpertConfig.from_dict(m.expert),
                                       max_steps=m.episodes.max_steps) \
                if m.negatives.types and m.negatives.anchors_per_episode > 0 else []
            write_table(rows, neg_path)
    finally:
        env.close()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sim_state_dim(cache: Path, jobs: list[TaskJob]) -> int | None:
    """The widest simulator state among the cached episodes of `jobs` (None: every one dropped): the
    padded width of `observation.sim_state`."""
    dims = []
    for job in jobs:
        for e in job.episodes:
            with np.load(cache / f"episode_{e.index:06d}.npz") as z:
                if "ctrl.states" in z:
                    dims.append(z["ctrl.states"].shape[1])
    return max(dims) if dims else None
