"""Decoded camera frames of a LeRobot dataset, cached once as a memory-mapped uint8 array.

    frames = open_frame_cache(ds, camera_keys, size, cache_dir)   # (N, V, 3, size, size) uint8

Videos are decoded once per episode and camera (LeRobot's own decoder), resized with
`srwm.inputs.prepare_images` -- the one resize the closed-loop evaluator uses too --
and written to `<cache_dir>/frames_<size>px_<key>.npy`, where the key fingerprints the
dataset files the frames come from. Rows follow the dataset's global frame `index`.
A training window then reads its frames with plain array indexing: no decode, no resize.

The cache is written to a temporary file and renamed, so an interrupted decode leaves no
half-written cache behind; a cache whose fingerprint no longer matches is rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from srwm.inputs import prepare_images


class FrameCacheError(RuntimeError):
    pass


def default_cache_dir(root: Path) -> Path:
    """Beside the dataset (`<parent>/.<name>.frames/`), so the dataset folder itself stays as built."""
    root = Path(root).resolve()
    return root.parent / f".{root.name}.frames"


def fingerprint(root: Path, camera_keys: tuple[str, ...], size: int) -> str:
    """sha256 over what the cached pixels depend on: info.json, the episode table and the media files."""
    root = Path(root)
    h = hashlib.sha256()
    h.update(json.dumps([list(camera_keys), int(size)]).encode())
    h.update((root / "meta" / "info.json").read_bytes())
    for sub in ("meta/episodes", "videos", "images"):
        base = root / sub
        if not base.is_dir():
            continue
        for p in sorted(base.rglob("*")):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


def _decode_episode(ds, ep: dict, key: str, rows: slice, timestamps: np.ndarray) -> np.ndarray:
    """One episode of one camera -> (E, H, W, 3) uint8, as stored."""
    feat = ds.meta.features[key]
    if feat["dtype"] == "video":
        from lerobot.datasets.video_utils import decode_video_frames

        path = ds.root / ds.meta.get_video_file_path(int(ep["episode_index"]), key)
        start = float(ep[f"videos/{key}/from_timestamp"])
        frames = decode_video_frames(path, [start + float(t) for t in timestamps], ds.tolerance_s,
                                     return_uint8=True)
        return frames.permute(0, 2, 3, 1).numpy()
    if feat["dtype"] == "image":
        imgs = ds.hf_dataset.with_format(None)[rows][key]  # PIL images, without LeRobot's float transform
        return np.stack([np.asarray(im.convert("RGB")) for im in imgs]).astype(np.uint8)
    raise FrameCacheError(f"{ds.root}: feature {key!r} is a {feat['dtype']!r}, not an image or video")


def open_frame_cache(ds, camera_keys: tuple[str, ...], size: int, cache_dir: Path | None = None,
                     progress: bool = True) -> np.ndarray:
    """The dataset's frames of `camera_keys` at `size` px: (N, V, 3, size, size) uint8, read-only memmap.

    ds: a `LeRobotDataset`; builds the cache on first use (tqdm progress), then only maps it.
    """
    root = Path(ds.root)
    for key in camera_keys:
        if key not in ds.meta.features:
            raise FrameCacheError(f"{root}: no camera feature {key!r} (has "
                                  f"{sorted(k for k in ds.meta.features if k.startswith('observation.images'))})")
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(root)
    key = fingerprint(root, camera_keys, size)
    path = cache_dir / f"frames_{size}px_{key[:20]}.npy"
    n = int(ds.meta.total_frames)
    shape = (n, len(camera_keys), 3, size, size)
    if path.exists():
        arr = np.load(path, mmap_mode="r")
        if arr.shape == shape and arr.dtype == np.uint8:
            return arr
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FrameCacheError(f"{root}: cannot create the frame cache folder {cache_dir} ({e}); "
                              "pass WindowConfig.cache_dir") from None
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
    from srwm.datasets.schema import frame_columns

    timestamps = frame_columns(ds.hf_dataset, ["timestamp"])["timestamp"].astype(np.float64)
    episodes = [ds.meta.episodes[i] for i in range(ds.meta.total_episodes)]
    try:
        from tqdm import tqdm

        for ep in tqdm(episodes, desc=f"decode frames {root.name} @{size}px", unit="ep", disable=not progress):
            a, b = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            for v, cam in enumerate(camera_keys):
                frames = _decode_episode(ds, ep, cam, slice(a, b), timestamps[a:b])
                if len(frames) != b - a:
                    raise FrameCacheError(f"{root}: episode {ep['episode_index']} camera {cam!r}: decoded "
                                          f"{len(frames)} frames, the episode has {b - a}")
                out[a:b, v] = prepare_images(frames, size).numpy()
        out.flush()
        del out
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return np.load(path, mmap_mode="r")


__all__ = ["FrameCacheError", "default_cache_dir", "fingerprint", "open_frame_cache"]
