"""Dataset-build throughput vs a plain OffScreenRenderEnv step-and-render loop, same run.

    python bench/build_throughput.py [--manifest data_manifests/smoke.toml] [--workers 1]

Both sides produce the same dataset frames -- the manifest's cameras, image size and
fps, for the same episode -- and both are timed from a cold task (env construction
included), with the heavy imports (torch / lerobot / libero) done before either clock
starts.

build     `build_dataset` end to end: plan, env, scripted expert, labels at 20 Hz, both
          cameras rendered at the dataset fps from restored states, role-binding
          projections, executed hard negatives, LeRobot write + video encoding, provenance.
baseline  LIBERO's OffScreenRenderEnv at its defaults (camera observations on, so
          `env.step` renders every camera at every 20 Hz control step), stepping the
          built episode's own control actions and keeping every stride-th observation:
          the same frames, no labels, nothing written.

Also printed: the steady-state pair (build: source + labels + rendering per episode,
from the episode records; baseline: the step loop without env construction), and CPU
seconds of this process (the machine may be shared; CPU time is what the work cost).
With --workers > 1 the generate stage runs in child processes, whose CPU time is not
counted here; compare wall time then.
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


def baseline(m, actions, init_state, bddl) -> dict:
    """Cold OffScreenRenderEnv, then the step loop; one kept frame per `stride` steps."""
    from libero.libero.envs import OffScreenRenderEnv

    from srwm.labeling.sim.env import reset_to

    with Clock() as c_env:
        env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=m.image_size, camera_widths=m.image_size,
                                 camera_names=list(m.cameras))
        env.seed(0)
        env.reset()
        reset_to(env, init_state)
    frames = []
    with Clock() as c_loop:
        for t, a in enumerate(actions):
            obs, *_ = env.step(a)
            if t % m.stride == 0:
                frames.append([obs[f"{c}_image"] for c in m.cameras])
    env.close()
    return dict(frames=len(frames), steps=len(actions), env=c_env, loop=c_loop)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", default=str(ROOT / "data_manifests" / "smoke.toml"))
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)

    import numpy as np
    import pyarrow.parquet as pq
    import lerobot.datasets.lerobot_dataset  # noqa: F401  imports outside both clocks
    import libero.libero.envs  # noqa: F401

    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import _load_init_states, build_dataset, plan_build

    m = load_manifest(args.manifest)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / m.name
        with Clock() as cb:
            build_dataset(m, out, workers=args.workers)
        info = json.loads((out / "meta" / "info.json").read_text())
        frames = info["total_frames"]
        eps = [json.loads(l) for l in (out / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
        if any(e.get("windows_of_source", 1) > 1 for e in eps) or len(eps) != sum(len(j.episodes) for j in plan_build(m)):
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
    k = 0
    for job in jobs:  # one cold env per task, as the build does
        init_states = _load_init_states(job.init_states_path)
        for e in job.episodes:
            b = baseline(m, per_ep[k], init_states[e.init_index], job.bddl_path)
            k += 1
            base["frames"] += b["frames"]
            base["steps"] += b["steps"]
            base["loop_wall"] += b["loop"].wall
            base["loop_cpu"] += b["loop"].cpu
            if e is job.episodes[0]:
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
    print(f"speed-up  wall {(frames / cb.wall) / (base['frames'] / b_wall):.2f}x   "
          f"cpu {(frames / cb.cpu) / (base['frames'] / b_cpu):.2f}x   (target >= 2x)")
    print(f"steady    build source+labels+render {gen_s:6.1f} s = {frames / gen_s:6.2f} frames/s   "
          f"baseline loop {base['loop_wall']:6.1f} s = {base['frames'] / base['loop_wall']:6.2f} frames/s   "
          f"-> {(frames / gen_s) / (base['frames'] / base['loop_wall']):.2f}x (wall; no env, negatives or writing)")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus")
    return 0


if __name__ == "__main__":
    sys.exit(main())
