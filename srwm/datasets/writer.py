"""Build one LeRobot v3 dataset from a data manifest (DESIGN §5–§7).

    plan_build(manifest)          every task resolved and parsed before anything is written
    build_dataset(manifest, out)  staged build: generate -> write -> rename

Stages, all under a staging folder beside the output (`.<name>.partial/`):
1. generate (per task, optionally in worker processes): the source steps the physics,
   the labels are computed at the 20 Hz control rate from the stored states, the
   cameras are rendered only at the dataset fps from restored states, and hard
   negatives are executed from stored states. Each episode lands atomically in
   `cache/` as one .npz, each task's negatives as one .parquet: `--resume` reuses them.
   Episodes start from LIBERO's sampler under their seed (or an official init state);
   a failed or raising source episode is retried under the next seed and recorded,
   never written as a positive. Negatives run in their own episode's scene.
2. write: `LeRobotDataset.create / add_frame / save_episode / finalize` into
   `staging/dataset`, train episodes first, then val (`info.json` `splits`), plus
   `negatives.parquet`, `meta/srwm_*.json(l)`, one scene file per episode
   (`meta/srwm_scenes/`, see `srwm.labeling.sim.scene`) and `provenance.mcap`;
   `stats.json` keeps continuous features only.
3. rename `staging/dataset` -> the output path. Until then nothing exists there.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import contextmanager
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from srwm.atomic import atomic_path, atomic_write_text
from srwm.confio import sha256_file
from srwm.datasets import schema
from srwm.datasets.manifest import Manifest

os.environ.setdefault("MUJOCO_GL", "egl")
# LeRobot encodes videos with SVT-AV1, which prints its configuration at info level to stderr
# for every episode; errors only (level 1), so a build's output stays readable
os.environ.setdefault("SVT_LOG", "1")


class BuildError(RuntimeError):
    pass


@dataclass
class EpisodeJob:
    index: int  # global, in manifest order
    init_index: int | None  # official init-state index / demo index; None for a sampled placement
    split: str
    seed: int  # the episode's RNG seed (action noise, deviations; env.seed before an official init)
    k: int  # repeat of this init state / placement seed
    demo: tuple[str, str] | None = None  # source "hdf5": (file, demo group name)
    placement: str = "official"  # "sampled" | "official" | "demo"
    placement_seed: int | None = None  # sampled: LIBERO's sampler seed (after retries: the one used)
    source: str = "expert"  # the source adapter of this episode (the manifest's, or "deviation")
    attempt: int = 0  # retries before this one (sampled placements: seed + RETRY_SEED_STRIDE * attempt)
    variant: int = 0  # running count of this source's episodes in the manifest (deviation kinds cycle by it)


@dataclass
class TaskJob:
    task_index: int
    suite: str | None
    task_id: int | None
    bddl_path: str
    init_states_path: str
    language: str  # the benchmark's task language (`task.language`): the frames' `task`
    spec_json: str
    episodes: list[EpisodeJob] = field(default_factory=list)
    bddl_language: str = ""  # the BDDL's own (:language ...)

    @property
    def spec(self):
        from srwm.labeling.taskspec import TaskSpec

        return TaskSpec.from_json(self.spec_json)


def _load_init_states(path: str) -> np.ndarray:
    if path.endswith(".npz"):
        with np.load(path) as z:
            return np.asarray(z["states"], dtype=np.float64)
    from srwm.labeling.sim.env import TaskRef, load_init_states

    return load_init_states(TaskRef("", 0, "", path, ""))


def plan_build(m: Manifest) -> list[TaskJob]:
    """Resolve and check every task (BDDL parse, fixture joints, init-state indices)."""
    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.fixtures import resolve_fixture_joints
    from srwm.datasets.sources import make_source

    make_source(m)  # an unavailable source fails here, before anything is written
    refs = []
    for sel in m.tasks:
        if sel.suite is not None:
            from srwm.labeling.sim.env import task_ref

            for i in sel.indices:
                try:
                    r = task_ref(sel.suite, i)
                except (KeyError, IndexError) as e:
                    raise BuildError(f"{m.path}: no task {i} in suite {sel.suite!r} ({e})") from None
                refs.append((sel.suite, i, r.bddl_path, r.init_states_path, r.language))
        else:
            from srwm.labeling.sim.env import init_states_for_bddl

            bddl = m.resolve(sel.bddl)
            init = m.resolve(sel.init_states) if sel.init_states else None
            if init is None:
                try:
                    init = init_states_for_bddl(bddl)
                except FileNotFoundError as e:
                    if m.source != "hdf5" and m.placement != "sampled":  # demos / samplers need none
                        raise BuildError(f"{m.path}: {e}; give tasks.init_states") from None
                    init = ""
            refs.append((None, None, bddl, init, None))
    demos = _demo_files(m, [r[2] for r in refs]) if m.source == "hdf5" else {}
    jobs, ep = [], 0
    per_source: dict[str, int] = {}
    for ti, (suite, tid, bddl, init, language) in enumerate(refs):
        spec = resolve_fixture_joints(parse_bddl(bddl))  # raises UnsupportedPredicate / BDDLError
        if spec.n_leaves > schema.MAX_LEAVES:
            raise BuildError(f"{bddl}: {spec.n_leaves} goal leaves > schema MAX_LEAVES={schema.MAX_LEAVES}")
        job = TaskJob(ti, suite, tid, bddl, init, language or spec.language, spec.to_json(),
                      bddl_language=spec.language)
        if m.source == "hdf5":
            for path, names in demos.get(ti, []):
                for split, i in m.init_splits():
                    if not 0 <= i < len(names):
                        raise BuildError(f"{m.path}: demo index {i} ({split}) out of range: {path} has "
                                         f"{len(names)} demos")
                    job.episodes.append(EpisodeJob(ep, i, split, m.seed + 1000 * ep, 0, demo=(path, names[i]),
                                                   placement="demo", source="hdf5"))
                    ep += 1
            jobs.append(job)
            continue
        n_init = len(_load_init_states(init)) if init else 0
        if m.placement == "official" or m.splits.test:
            for split, i in ([(s, i) for s, i in m.init_splits()] if m.placement == "official" else []) + \
                    [("test", i) for i in m.splits.test]:
                if not 0 <= i < n_init:
                    raise BuildError(f"{m.path}: init index {i} ({split}) out of range: {init} has {n_init}")
        pools = [(split, i, m.source) for split, i in m.init_splits()]
        pools += [(m.deviation.split, s, "deviation") for s in m.deviation.seeds]
        for split, i, source in pools:
            sampled = m.placement == "sampled" or source == "deviation" and m.source != "deviation"
            for k in range(m.episodes.per_init):
                job.episodes.append(EpisodeJob(
                    ep, None if sampled else i, split, m.seed + 1000 * ep + k, k,
                    placement="sampled" if sampled else "official", placement_seed=i if sampled else None,
                    source=source, variant=per_source.get(source, 0)))
                per_source[source] = per_source.get(source, 0) + 1
                ep += 1
        jobs.append(job)
    return jobs


def _demo_files(m: Manifest, bddls: list[str]) -> dict[int, list[tuple[str, list[str]]]]:
    """task index -> [(hdf5 path, demo names in order)], matched by the file's BDDL name."""
    from srwm.labeling.sources.hdf5 import DemoFormatError, read_demo_file

    by_name = {}
    for ti, b in enumerate(bddls):
        by_name.setdefault(os.path.basename(b), ti)
    out: dict[int, list] = {}
    for p in map(m.resolve, m.hdf5.paths):
        try:
            f = read_demo_file(p, load_obs=False)
        except DemoFormatError as e:
            raise BuildError(f"{m.path}: {e}") from None
        name = os.path.basename(f.bddl_file_name or "")
        if name not in by_name:
            raise BuildError(f"{m.path}: {p} records BDDL {name or '(none)'!r}, which is no task of the "
                             f"manifest ({', '.join(sorted(by_name))})")
        out.setdefault(by_name[name], []).append((p, [e.name for e in f.episodes]))
    for ti, b in enumerate(bddls):
        if ti not in out:
            raise BuildError(f"{m.path}: no [hdf5] file records the BDDL of task {ti} ({os.path.basename(b)})")
    return out


# ----------------------------------------------------------------------------- generate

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
    from srwm.labeling.events import label_episode
    from srwm.labeling.sim.env import set_state
    from srwm.labeling.sim.scene import set_model_scene

    states, actions = source_ep.states, source_ep.actions
    if source_ep.scene is not None:  # label and render in the episode's own scene
        set_model_scene(env, source_ep.scene["body_pos"], source_ep.scene["body_quat"])
    frames_sig = []
    for s in states:
        set_state(env, s)
        frames_sig.append(reader.read())
    from srwm.labeling.events import EpisodeSignals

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
        import gzip

        out["scene.xml_gz"] = np.frombuffer(gzip.compress(source_ep.scene["model_xml"].encode(), 6), np.uint8)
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
        from srwm.datasets.sources import SourceWindow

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

    from srwm.datasets.manifest import RETRY_SEED_STRIDE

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
            reason = None if sep.success else "source episode failed (task not solved)"
        if reason is None or (not m.require_success and sep is not None):
            return sep, job, failures
        failures.append(dict(attempt=r, placement_seed=job.placement_seed, init_index=job.init_index,
                             reason=reason))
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


def generate_task(m: Manifest, job: TaskJob, cache: Path, progress=None) -> None:
    """All episodes of one task, then its negatives; skips what `cache` already holds."""
    from srwm.datasets.sources import make_source
    from srwm.labeling.sim.render import FrameRenderer, make_build_env
    from srwm.labeling.sim.signals import SignalReader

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
        sources = {k: make_source(m, k) for k in {e.source for e in job.episodes}}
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
            from srwm.labeling.negatives import make_task_negatives, write_table

            eps = []
            for e, p in zip(job.episodes, ep_paths):
                with np.load(p) as z:
                    if "ctrl.states" not in z:
                        continue
                    wins = json.loads(str(z["meta"]))["windows"]
                    eps.append(dict(index=e.index, seed=e.seed, states=z["ctrl.states"], actions=z["ctrl.actions"],
                                    gripper=z["ctrl.gripper"] if "ctrl.gripper" in z else None,
                                    ctrl=z["ctrl.ctrl"] if "ctrl.ctrl" in z else None,
                                    warm=z["ctrl.warm"] if "ctrl.warm" in z else None,
                                    scene=dict(body_pos=z["scene.body_pos"], body_quat=z["scene.body_quat"])
                                    if "scene.body_pos" in z else None,
                                    signals={k[4:]: z[k] for k in z.files if k.startswith("sig.")},
                                    windows=_negative_windows(wins, m.stride)))
            rows = make_task_negatives(env, spec, eps, m.negatives, m.stride, m.seed + job.task_index,
                                       reader=reader) \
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


def _stop_workers(ex: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers (each runs a whole task, minutes) and drop queued tasks. Finished
    episodes are already in the cache, so `--resume` picks up from them."""
    procs = list((getattr(ex, "_processes", None) or {}).values())  # terminate_workers() is Python 3.14+
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.terminate()
    for p in procs:
        p.join(10)


def _worker(args):
    m, job, cache = args
    generate_task(m, job, Path(cache))
    return job.task_index


# ----------------------------------------------------------------------------- write

def _coverage(arrays: dict, L: int) -> dict[str, float]:
    cov = {}
    for k, v in arrays.items():
        if not k.startswith("mask."):
            continue
        v = np.asarray(v)
        if v.ndim >= 2 and v.shape[1] == schema.MAX_LEAVES:
            v = v[:, :L]
        cov[k[5:]] = float(v.mean()) if v.size else 0.0
    return cov


@contextmanager
def _no_image_embedding(features: dict):
    """LeRobot's `save_episode` maps `datasets.embed_table_storage` over every row to
    inline image files into the parquet. A dataset with videos has no image feature, so
    the map is an identity -- but row by row over ~60 features it costs ~30 ms a frame,
    about half the cost of rendering both cameras. Skip it then: the written table is
    equal (data, schema and HF feature metadata; checked by hand on the smoke build)."""
    if any(f["dtype"] == "image" for f in features.values()):
        yield
        return
    import lerobot.datasets.dataset_writer as dw

    orig = dw.embed_images
    dw.embed_images = lambda ds: ds
    try:
        yield
    finally:
        dw.embed_images = orig


SPLIT_ORDER = ("train", "val")


def _save_episode_scene(root: Path, n: int, arrays: dict, meta: dict, fs: int, fe: int, stride: int) -> str:
    """meta/srwm_scenes/episode_<n>.npz of a dataset episode of source frames [fs, fe)."""
    import gzip

    from srwm.labeling.sim.scene import save_scene, scene_path

    steps = np.arange(fs, fe + 1) * stride  # every frame and the state after the last
    model = dict(model_xml=gzip.decompress(arrays["scene.xml_gz"].tobytes()).decode(),
                 body_pos=arrays["scene.body_pos"], body_quat=arrays["scene.body_quat"])
    e = meta["episode"]
    info = dict(dataset_episode=n, bddl=os.path.basename(meta["bddl_path"]), bddl_path=meta["bddl_path"],
                suite=meta["suite"], task_id=meta["task_id"], placement=e["placement"],
                placement_seed=e["placement_seed"], init_index=e["init_index"], seed=e["seed"],
                source_frame_start=int(fs), stride=int(stride))
    p = scene_path(root, n)
    save_scene(p, model, arrays["ctrl.states"][steps], arrays["ctrl.ctrl"][steps] if "ctrl.ctrl" in arrays else None,
               arrays["ctrl.warm"][steps] if "ctrl.warm" in arrays else None, info)
    return str(p.relative_to(root))


def write_dataset(m: Manifest, jobs: list[TaskJob], cache: Path, root: Path, repo_id: str) -> list[dict]:
    """Cached episodes -> LeRobot v3 dataset at `root` (must not exist). Returns episode records.

    Episodes are written split by split (train, then val) so that `info.json` `splits`
    are two contiguous ranges; within a split in manifest order."""
    import av
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    av.logging.set_level(av.logging.ERROR)  # the mp4 muxer's info lines ("second pass") stay out of the output
    eps = [(job, e) for job in jobs for e in job.episodes]
    eps.sort(key=lambda je: (SPLIT_ORDER.index(je[1].split), je[1].index))
    dims = []
    for job, e in eps:
        with np.load(cache / f"episode_{e.index:06d}.npz") as z:
            if "ctrl.states" in z:
                dims.append(z["ctrl.states"].shape[1])
    if not dims:
        raise BuildError(f"{m.path}: no episode to write (all dropped?)")
    S = max(dims)
    feats = schema.features(list(m.cameras), m.image_size, S, m.stride, m.use_videos)
    ds = LeRobotDataset.create(repo_id, m.fps, feats, root=root, robot_type="panda", use_videos=m.use_videos)
    records = []
    n_written = 0
    try:
        for job, e in tqdm(eps, desc=f"write {m.name}", unit="ep", leave=False):
            with np.load(cache / f"episode_{e.index:06d}.npz") as z:
                meta = json.loads(str(z["meta"]))
                if "dropped" in meta:
                    records.append({**meta, "dataset_episode": None})
                    continue
                arrays = {k: z[k] for k in z.files}
            F = len(arrays["action"])
            states = arrays["ctrl.states"][np.arange(F) * m.stride]
            pad = np.zeros((F, S), np.float64)
            pad[:, : states.shape[1]] = states
            arrays["observation.sim_state"] = pad
            arrays["observation.sim_state_len"] = np.full((F, 1), states.shape[1], np.int64)
            n_leaves = len(json.loads(job.spec_json)["goal_leaves"])
            windows = meta.pop("windows")
            for wi, w in enumerate(windows):
                fs, fe = w["frame_start"], w["frame_end"]
                rec = {**meta, "pool": w["pool"], "source_episode": w["source_episode"], "window_index": wi,
                       "window": w, "windows_of_source": len(windows)}
                if fe - fs < MIN_WINDOW_FRAMES:
                    records.append({**rec, "dataset_episode": None,
                                    "dropped": f"window of {fe - fs} frame(s) < {MIN_WINDOW_FRAMES}"})
                    continue
                valid = np.zeros((F, 1), np.float32)
                valid[w["positive_frame_start"]:fe] = 1.0
                arrays["mask.action"] = valid
                for t in range(fs, fe):
                    frame = {k: arrays[k][t] for k in feats}
                    frame["task"] = job.language
                    ds.add_frame(frame)
                with _no_image_embedding(feats):
                    ds.save_episode(parallel_encoding=False)
                cov = _coverage({k: v[fs:fe] for k, v in arrays.items() if k in feats}, n_leaves)
                sc = _save_episode_scene(root, n_written, arrays, meta, fs, fe, m.stride) \
                    if "scene.xml_gz" in arrays else None
                records.append({**rec, "dataset_episode": n_written, "frames": fe - fs, "stride": m.stride,
                                "sim_state_len": int(states.shape[1]), "coverage": cov, "scene": sc,
                                "positive_frame_start": int(w["positive_frame_start"] - fs)})
                n_written += 1
    finally:
        ds.finalize()
    return records


# features whose values are categories, ids, flags or padding: no mean / std / quantiles
# (a median of a phase id or a q01 == q99 of a per-episode constant mislead a LeRobot user);
# observation.sim_state mixes scene layouts and padding, so it gets none either
_CONTINUOUS_LABELS = ("label.fixture_joint", "label.target_center.", "label.goal_center.", "label.target_box.",
                      "label.goal_box.")


def _stats_kept(key: str, feat: dict) -> bool:
    if feat.get("dtype") in ("video", "image"):
        return True
    if key in ("observation.state", "action", "action.substeps"):
        return True
    return key.startswith(_CONTINUOUS_LABELS)


def _json_write(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=4))


def _fix_info_and_stats(root: Path, records: list[dict]) -> dict:
    """`info.json` splits from the written episodes (LeRobot's "start:end" ranges) and
    `stats.json` restricted to continuous features. -> the splits."""
    meta = root / "meta"
    info = json.loads((meta / "info.json").read_text())
    written = [r for r in records if r["dataset_episode"] is not None]
    splits = {}
    for sp in SPLIT_ORDER:
        idx = [r["dataset_episode"] for r in written if r["episode"]["split"] == sp]
        if idx:
            if idx != list(range(idx[0], idx[-1] + 1)):
                raise BuildError(f"{root}: {sp} episodes are not contiguous: {idx}")
            splits[sp] = f"{idx[0]}:{idx[-1] + 1}"
    info["splits"] = splits
    _json_write(meta / "info.json", info)
    st = meta / "stats.json"
    if st.exists():
        stats = json.loads(st.read_text())
        feats = info["features"]
        _json_write(st, {k: v for k, v in stats.items() if k in feats and _stats_kept(k, feats[k])})
    return splits


def _write_meta(m: Manifest, jobs, records, root: Path, repo_id: str, hashes: dict, build: dict) -> None:
    meta = root / "meta"
    splits = _fix_info_and_stats(root, records)
    (meta / "srwm.json").write_text(json.dumps(dict(
        repo_id=repo_id, manifest=m.name, manifest_hash=m.hash(), label_schema_version=schema.SCHEMA_VERSION,
        phases=list(schema.PHASES), max_leaves=schema.MAX_LEAVES, control_hz=schema.CONTROL_HZ,
        stride=m.stride, cameras={schema.CAMERA_KEYS[c]: c for c in m.cameras}, input_hashes=hashes,
        # H and J of the negatives (and of the training chunks), in 20 Hz control steps: a
        # loader given a model config with another H / J must refuse this dataset
        chunk=m.negatives.chunk, segments=m.negatives.segments, time_base="control steps at 20 Hz",
        splits=splits, placement=m.placement, test_inits=list(m.splits.test),
        fixture_rest_tol=_fixture_rest_tol(), replay_tol=_replay_tol(), scenes="meta/srwm_scenes",
        negatives="negatives.parquet", provenance="provenance.mcap", build=build,
    ), indent=2))
    (meta / "srwm_tasks.jsonl").write_text("".join(json.dumps(dict(
        task_index=j.task_index, suite=j.suite, task_id=j.task_id, language=j.language,
        bddl_language=j.bddl_language, bddl=os.path.basename(j.bddl_path),
        entities=json.loads(j.spec_json)["objects"] | json.loads(j.spec_json)["fixtures"],
        taskspec=json.loads(j.spec_json))) + "\n" for j in jobs))
    by_task = {j.task_index: json.loads(j.spec_json) for j in jobs}
    with open(meta / "srwm_episodes.jsonl", "w") as f:
        for r in sorted((r for r in records if r["dataset_episode"] is not None), key=lambda r: r["dataset_episode"]):
            e = r["episode"]
            f.write(json.dumps({**r, "split": e["split"], "placement": e["placement"],
                                "placement_seed": e["placement_seed"], "init_index": e["init_index"],
                                "source": e["source"], "taskspec": by_task[r["task_index"]]}) + "\n")
    # the schema version is in info.json as a feature note: features["label.phase"]["info"]
    img = root / "images"  # LeRobot's frame staging folder, empty once videos are encoded
    if img.is_dir() and not any(p.is_file() for p in img.rglob("*")):
        shutil.rmtree(img)


def _fixture_rest_tol() -> float:
    from srwm.labeling.sim.signals import FIXTURE_REST_TOL

    return FIXTURE_REST_TOL


def _replay_tol() -> float:
    from srwm.labeling.sim.scene import REPLAY_TOL

    return REPLAY_TOL


def build_summary(records: list[dict], negatives: dict) -> dict:
    """What the build dropped and retried (for `inspect` and the provenance)."""
    src = {}
    for r in records:  # one entry per source episode (its windows share the record's episode)
        src.setdefault(r["episode"]["index"], r)
    return dict(source_episodes=len(src),
                failed_source_episodes=sum(1 for r in src.values() if _source_failed(r)),
                retries=sum(r.get("retries", 0) for r in src.values()),
                retried_then_succeeded=sum(1 for r in src.values() if r.get("retries") and r.get("success")),
                failure_reasons=sorted({f["reason"] for r in src.values() for f in r.get("failures", [])}),
                failed_by_task=_failed_by_task(src.values()),
                negatives=negatives)


def _source_failed(r: dict) -> bool:
    """A source episode that produced nothing (dropped before any step was kept)."""
    return bool(r.get("dropped")) and not r.get("steps")


def _failed_by_task(src) -> list[dict]:
    """Per suite task with a dropped source episode: how many of its source episodes were dropped, and why."""
    out: dict[tuple, dict] = {}
    for r in src:
        t = out.setdefault((r["suite"], r["task_id"]), dict(suite=r["suite"], task_id=r["task_id"],
                                                            language=r["language"], failed=0, of=0, reasons=set()))
        t["of"] += 1
        if _source_failed(r):
            t["failed"] += 1
            t["reasons"].update(f["reason"] for f in r.get("failures", []))
    return [{**t, "reasons": sorted(t["reasons"])} for _, t in sorted(out.items()) if t["failed"]]


def input_hashes(m: Manifest, jobs) -> dict:
    return dict(
        manifest_file=sha256_file(m.path) if m.path else None,
        manifest=m.hash(),
        bddl={os.path.basename(j.bddl_path): sha256_file(j.bddl_path) for j in jobs},
        init_states={os.path.basename(j.init_states_path): sha256_file(j.init_states_path) for j in jobs
                     if j.init_states_path},
        hdf5={os.path.basename(p): sha256_file(m.resolve(p)) for p in m.hdf5.paths},
    )


def staging_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.partial"


def build_dataset(m: Manifest, out: str | Path, workers: int = 1, resume: bool = False, log=print) -> Path:
    """Build `m` into `out` (see module docstring). Returns the output path."""
    from tqdm import tqdm

    out = Path(out)
    if out.exists():
        raise BuildError(f"{out} already exists; remove it or pass another --out")
    jobs = plan_build(m)  # all validation before anything is written
    stage = staging_dir(out)
    stamp = stage / "manifest.json"
    if stage.exists():
        if not resume:
            shutil.rmtree(stage)
        elif not stamp.exists() or json.loads(stamp.read_text())["hash"] != m.hash():
            raise BuildError(f"{stage}: a partial build of a different manifest; remove it or drop --resume")
    elif resume:
        log(f"srwm-label: nothing to resume at {stage}; building from scratch")
    cache = stage / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    stamp.write_text(json.dumps({"hash": m.hash(), "manifest": m.to_dict()}))
    n_eps = sum(len(j.episodes) for j in jobs)
    with tqdm(total=n_eps, desc=f"generate {m.name}", unit="ep") as bar:
        if workers > 1 and len(jobs) > 1:
            import multiprocessing as mp

            ex = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn"))
            try:
                for ti in ex.map(_worker, [(m, j, str(cache)) for j in jobs]):
                    bar.update(len(jobs[ti].episodes))
            except BaseException:  # interrupted or a worker failed: stop the others now, not after their task
                _stop_workers(ex)
                raise
            ex.shutdown()
        else:
            for j in jobs:
                generate_task(m, j, cache, progress=bar.update)
    repo_id = f"srwm/{m.name}"
    root = stage / "dataset"
    if root.exists():  # a write stage that was interrupted: redo it from the cache
        shutil.rmtree(root)
    records = write_dataset(m, jobs, cache, root, repo_id)
    hashes = input_hashes(m, jobs)
    from srwm.labeling.negatives import merge_tables

    ep_map = {(r["episode"]["index"], r.get("window_index", 0)): (r["dataset_episode"], r["window"]["frame_start"])
              for r in records if r["dataset_episode"] is not None}
    neg = merge_tables([cache / f"negatives_task_{j.task_index:04d}.parquet" for j in jobs], ep_map,
                       root / "negatives.parquet")
    build = build_summary(records, neg)
    _write_meta(m, jobs, records, root, repo_id, hashes, build)
    from srwm.datasets.provenance import write_provenance

    write_provenance(root / "provenance.mcap", m, records, hashes, build)
    os.replace(root, out)
    shutil.rmtree(stage)
    return out


__all__ = ["BuildError", "episode_windows", "plan_build", "build_dataset", "generate_task", "write_dataset", "staging_dir",
           "frame_labels"]
