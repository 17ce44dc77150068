"""Dataset-build throughput vs a plain OffScreenRenderEnv step-and-render loop, same run.

    python bench/build_throughput.py [--manifest data_manifests/smoke.toml] [--workers 1]

build:    `srwm-label build` of the manifest end to end (expert physics, labels at 20 Hz,
          two cameras rendered at the dataset fps from restored states, executed
          negatives, LeRobot write + video encoding, provenance), frames/s = dataset
          frames / wall time.
baseline: LIBERO's OffScreenRenderEnv with both cameras as observations (what a naive
          recorder does), stepping the same episode's actions; one 2-camera frame per
          control step, frames/s = steps / wall time. Same image size.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]


def baseline(m, actions, init_state, bddl) -> tuple[int, float]:
    from libero.libero.envs import OffScreenRenderEnv

    from srwm.labeling.sim.env import reset_to

    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=m.image_size, camera_widths=m.image_size,
                             camera_names=list(m.cameras))
    env.seed(0)
    env.reset()
    reset_to(env, init_state)
    t0 = time.perf_counter()
    for a in actions:
        obs, *_ = env.step(a)
        assert all(f"{c}_image" in obs for c in m.cameras)
    dt = time.perf_counter() - t0
    env.close()
    return len(actions), dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", default=str(ROOT / "data_manifests" / "smoke.toml"))
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)

    import json

    import pyarrow.parquet as pq

    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import build_dataset, plan_build, _load_init_states

    m = load_manifest(args.manifest)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / m.name
        t0 = time.perf_counter()
        build_dataset(m, out, workers=args.workers)
        t_build = time.perf_counter() - t0
        info = json.loads((out / "meta" / "info.json").read_text())
        frames = info["total_frames"]
        eps = [json.loads(l) for l in (out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
        steps = sum(e["steps"] for e in eps)
        neg = pq.read_table(out / "negatives.parquet").num_rows
        # the first episode's actions, replayed in the naive loop
        data = pq.read_table(sorted((out / "data").rglob("*.parquet"))[0]).to_pandas()
        ep0 = data[data["episode_index"] == 0]
        import numpy as np

        actions = np.concatenate([np.stack(x) for x in ep0["action.substeps"]]).astype(np.float64)
    job = plan_build(m)[0]
    init = _load_init_states(job.init_states_path)[job.episodes[0].init_index]
    n_base, t_base = baseline(m, actions, init, job.bddl_path)
    fps_build, fps_base = frames / t_build, n_base / t_base
    print(f"manifest {m.name}: {len(eps)} episode(s), {steps} control steps, {frames} frames at {m.fps} fps, "
          f"{len(m.cameras)} cameras {m.image_size}x{m.image_size}, {neg} executed negatives")
    print(f"build     {frames:5d} frames in {t_build:6.1f} s = {fps_build:6.2f} frames/s "
          f"({steps / t_build:.1f} control steps/s, everything included)")
    print(f"baseline  {n_base:5d} frames in {t_base:6.1f} s = {fps_base:6.2f} frames/s "
          f"(OffScreenRenderEnv step + render, no labels, no writing)")
    print(f"speed-up  {fps_build / fps_base:.2f}x  (target >= 2x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
