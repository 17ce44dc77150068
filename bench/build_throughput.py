"""Dataset-build throughput vs a plain LIBERO step-and-render loop over the same frames, same run.

    python bench/build_throughput.py [--manifest data_manifests/smoke.toml] [--workers 1] [--target 0.25]

Both sides produce the same dataset frames -- the manifest's cameras, image size, render
settings (shadows / reflections off when `fast_render`) and kept frames (one per stride
control steps), for the same episode in the same placement -- and both are timed from a
cold task (env construction included), with the heavy imports done before either clock.

build     `build_dataset` end to end: plan, env, scripted expert, labels at 20 Hz, both
          cameras rendered at the dataset fps from restored states, role-binding
          projections, executed hard negatives, scenes, LeRobot write + video encoding.
baseline  LIBERO's OffScreenRenderEnv with the build's render settings, placed as the
          episode was, stepping the episode's own control actions and rendering both
          cameras at the kept frames only: the same pictures, no expert, no labels,
          nothing written.

The build does strictly more than the baseline (it plans the expert, labels, executes
negatives and writes), so the ratio build / baseline frames per second is at most 1: it
says what the whole labelled dataset costs over the bare pictures. The bench exits 1
when that ratio (CPU time with --workers 1, wall time otherwise) is below --target
(default 0.4: the labelled dataset costs at most 2.5x the bare pictures). Measured on
the smoke manifest, 2 shared cores at load ~13: cpu 0.55, wall 0.11 (wall is what the
other jobs on the machine left).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]


class Clock:
    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def baseline(m, actions, episode: dict, init_states, bddl) -> dict:
    """Cold render env with the build's settings, the episode's placement, then the step loop
    rendering the kept frames (one per `stride` steps) only."""
    from libero.libero.envs import OffScreenRenderEnv

    from srwm.labeling.sim.env import reset_to, sample_placement
    from srwm.labeling.sim.render import disable_shadows_and_reflections

    e = episode["episode"]
    with Clock() as c_env:
        # the build env's settings: soft resets keep the model (and so the render settings)
        env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=m.image_size, camera_widths=m.image_size,
                                 camera_names=list(m.cameras), use_camera_obs=False, ignore_done=True,
                                 hard_reset=False)
        env.reset()
        if m.fast_render:
            disable_shadows_and_reflections(env)
        if e["placement"] == "sampled":
            sample_placement(env, e["placement_seed"])
        else:
            reset_to(env, init_states[e["init_index"]], reset=True, seed=e["seed"])
    frames = []
    sim = env.env.sim
    with Clock() as c_loop:
        for t, a in enumerate(actions):
            if t % m.stride == 0:
                frames.append([sim.render(width=m.image_size, height=m.image_size, camera_name=c)[::-1, ::-1]
                               for c in m.cameras])
            env.step(a)
    env.close()
    return dict(frames=len(frames), steps=len(actions), env=c_env, loop=c_loop)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", default=str(ROOT / "data_manifests" / "smoke.toml"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--target", type=float, default=0.4,
                    help="least build / baseline frames-per-second ratio, on CPU time with --workers 1 "
                         "(the machine may be shared), else on wall time (exit 1 below it)")
    args = ap.parse_args(argv)

    import numpy as np
    import pyarrow.parquet as pq
    import lerobot.datasets.lerobot_dataset  # noqa: F401  imports outside both clocks
    import libero.libero.envs  # noqa: F401

    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.build_plan import _load_init_states, plan_build
    from srwm.datasets.writer import build_dataset

    m = load_manifest(args.manifest)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / m.name
        with Clock() as cb:
            build_dataset(m, out, workers=args.workers)
        info = json.loads((out / "meta" / "info.json").read_text())
        frames = info["total_frames"]
        eps = [json.loads(l) for l in (out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
        if any(e.get("windows_of_source", 1) > 1 for e in eps):
            raise SystemExit(f"{m.name}: the bench pairs one dataset episode with one source episode "
                             "(no windowed or dropped episodes)")
        steps = sum(e["steps"] for e in eps)
        gen_s = sum(e["seconds"] for e in eps if e.get("window_index", 0) == 0)
        neg = pq.read_table(out / "negatives.parquet").num_rows
        # the episodes' own control actions, replayed by the baseline
        data = pq.read_table(sorted((out / "data").rglob("*.parquet"))[0]).to_pandas()
        per_ep = [np.concatenate([np.stack(x) for x in data[data["episode_index"] == e["dataset_episode"]]
                                  ["action.substeps"]]).astype(np.float64) for e in eps]
    jobs = plan_build(m)
    base = dict(frames=0, steps=0, env_wall=0.0, env_cpu=0.0, loop_wall=0.0, loop_cpu=0.0)
    by_task = {}
    for k, e in enumerate(eps):
        by_task.setdefault(e["task_index"], []).append(k)
    for job in jobs:  # one cold env per task, as the build does
        init_states = _load_init_states(job.init_states_path) if job.init_states_path else None
        for k in by_task.get(job.task_index, []):
            b = baseline(m, per_ep[k], eps[k], init_states, job.bddl_path)
            e = eps[k]
            base["frames"] += b["frames"]
            base["steps"] += b["steps"]
            base["loop_wall"] += b["loop"].wall
            base["loop_cpu"] += b["loop"].cpu
            if k == by_task[job.task_index][0]:
                base["env_wall"] += b["env"].wall
                base["env_cpu"] += b["env"].cpu
    assert base["frames"] == frames, (base["frames"], frames)
    b_wall, b_cpu = base["env_wall"] + base["loop_wall"], base["env_cpu"] + base["loop_cpu"]
    print(f"manifest {m.name}: {len(eps)} episode(s), {steps} control steps, {frames} frames at {m.fps} fps "
          f"(stride {m.stride}), {len(m.cameras)} cameras {m.image_size}x{m.image_size}, {neg} executed negatives, "
          f"workers {args.workers}")
    print(f"build     {frames:5d} frames  wall {cb.wall:6.1f} s = {frames / cb.wall:6.2f} frames/s   "
          f"cpu {cb.cpu:6.1f} s = {frames / cb.cpu:6.2f} frames/s   (everything, env construction included)")
    print(f"baseline  {base['frames']:5d} frames  wall {b_wall:6.1f} s = {base['frames'] / b_wall:6.2f} frames/s   "
          f"cpu {b_cpu:6.1f} s = {base['frames'] / b_cpu:6.2f} frames/s   "
          f"(env construction {base['env_wall']:.1f} s + {base['steps']} steps rendering both cameras)")
    r_wall, r_cpu = (frames / cb.wall) / (base['frames'] / b_wall), (frames / cb.cpu) / (base['frames'] / b_cpu)
    on = "cpu" if args.workers == 1 else "wall"  # child processes' CPU is not counted here
    ok = (r_cpu if on == "cpu" else r_wall) >= args.target
    print(f"ratio     wall {r_wall:.3f}   cpu {r_cpu:.3f}   (build / baseline frames per second; target "
          f"{on} >= {args.target:g}: {'met' if ok else 'MISSED'})")
    print(f"steady    build source+labels+render {gen_s:6.1f} s = {frames / gen_s:6.2f} frames/s   "
          f"baseline loop {base['loop_wall']:6.1f} s = {base['frames'] / base['loop_wall']:6.2f} frames/s   "
          f"-> {(frames / gen_s) / (base['frames'] / base['loop_wall']):.3f} (wall; no env, negatives or writing)")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
