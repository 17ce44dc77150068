"""Stage 2 of a build (``writer.build_dataset``): the cached episodes written as a LeRobot v3 dataset.

``LeRobotDataset.create / add_frame / save_episode / finalize``, train episodes first, then val
(``info.json`` ``splits``), one scene file per episode (``meta/srwm_scenes/``), ``meta/srwm*.json(l)``;
``stats.json`` keeps continuous features only.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import av
import lerobot.datasets.dataset_writer as dw
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tqdm import tqdm

from srwm.atomic import atomic_write_text
from srwm.datasets import schema
from srwm.datasets.build_generate import MIN_WINDOW_FRAMES, sim_state_dim
from srwm.datasets.build_plan import BuildError, TaskJob
from srwm.datasets.manifest import Manifest
from srwm.labeling.sim.scene import REPLAY_TOL, save_scene, scene_path
from srwm.labeling.sim.signals import FIXTURE_REST_TOL
from srwm.sched import normal_scheduling
from srwm.timebase import TimeBase

# LeRobot encodes videos with SVT-AV1, which prints its configuration at info level to stderr
# for every episode; errors only (level 1), so a build's output stays readable
os.environ.setdefault("SVT_LOG", "1")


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
    orig = dw.embed_images
    dw.embed_images = lambda ds: ds
    try:
        yield
    finally:
        dw.embed_images = orig


SPLIT_ORDER = ("train", "val")


def _save_episode_scene(root: Path, n: int, arrays: dict, meta: dict, fs: int, fe: int, stride: int) -> str:
    """meta/srwm_scenes/episode_<n>.npz of a dataset episode of source frames [fs, fe)."""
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


def quiet_libav() -> None:
    """Errors only from FFmpeg, on both of its logging paths: PyAV's callback (``set_level``) and FFmpeg's
    own default callback (``set_libav_level``), which LeRobot's encoder restores after every episode
    (``restore_default_callback``), so the mp4 muxer's "Starting second pass" info lines of each video
    concatenation stay out of a build's output."""
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)


def write_dataset(m: Manifest, jobs: list[TaskJob], cache: Path, root: Path, repo_id: str,
                  state_dim: int | None = None) -> list[dict]:
    """Cached episodes -> LeRobot v3 dataset at `root` (must not exist). Returns episode records.

    Episodes are written split by split (train, then val) so that `info.json` `splits`
    are two contiguous ranges; within a split in manifest order. `state_dim`: the width
    `observation.sim_state` is padded to (default: the widest of these episodes); the parts of
    a sharded build pass the whole build's, so that LeRobot's aggregation sees one feature shape."""
    quiet_libav()
    eps = [(job, e) for job in jobs for e in job.episodes]
    eps.sort(key=lambda je: (SPLIT_ORDER.index(je[1].split), je[1].index))
    S = state_dim or sim_state_dim(cache, jobs)
    if S is None:
        raise BuildError(f"{m.path}: no episode to write (all dropped?)")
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
                with _no_image_embedding(feats), normal_scheduling():  # SVT-AV1 would run real-time (srwm.sched)
                    ds.save_episode(parallel_encoding=False)
                cov = _coverage({k: v[fs:fe] for k, v in arrays.items() if k in feats}, n_leaves)
                sc = _save_episode_scene(root, n_written, arrays, meta, fs, fe, m.stride) \
                    if "scene.xml_gz" in arrays else None
                records.append({**rec, "dataset_episode": n_written, "frames": fe - fs, "stride": m.stride,
                                "sim_state_len": int(states.shape[1]), "coverage": cov, "scene": sc,
                                "positive_frame_start": int(w["positive_frame_start"] - fs)})
                n_written += 1
    finally:
        with normal_scheduling():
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
        time_base=TimeBase(m.negatives.chunk, m.negatives.segments, schema.CONTROL_HZ, m.stride).to_dict(),
        splits=splits, placement=m.placement, test_inits=list(m.splits.test),
        fixture_rest_tol=FIXTURE_REST_TOL, replay_tol=REPLAY_TOL, scenes="meta/srwm_scenes",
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


