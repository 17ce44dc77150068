"""Training-window throughput: the cached loader against one training step of the cpu SR-WM, same run.

    python bench/windows_throughput.py                      # builds data_manifests/smoke.toml to a temp dir
    python bench/windows_throughput.py --data DATASET [--batch-size 8] [--batches 50] [--steps 5]

Loader: `TrainingWindows` (frames already in the memory-mapped cache; building the cache
is timed apart) -> `WindowSampler` -> `DataLoader` -> `collate_windows`, in this one
process with one torch thread, as each DataLoader worker runs it. Training step: forward + `srwm_objective` + backward + AdamW step of
the `cpu` SR-WM on a batch of the same size from that loader (median of `--steps` after
two warm-up steps, torch's default threads). Target: the loader delivers at least 3
batches in the time of one training step; exit 1 when missed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

TARGET = 3.0
ROOT = Path(__file__).resolve().parents[1]


def _dataset(path: str | None, tmp: str) -> Path:
    if path:
        return Path(path)
    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import build_dataset

    out = Path(tmp) / "smoke"
    print(f"building data_manifests/smoke.toml into {out} (about a minute) ...", flush=True)
    return build_dataset(load_manifest(ROOT / "data_manifests" / "smoke.toml"), out, log=lambda *a: None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", help="a built srwm dataset (default: build the smoke manifest)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--batches", type=int, default=50, help="loader batches timed")
    ap.add_argument("--steps", type=int, default=5, help="training steps timed (after 2 warm-up)")
    args = ap.parse_args(argv)

    from srwm.datasets.sampler import WindowSampler
    from srwm.datasets.windows import TrainingWindows, WindowConfig, collate_windows
    from srwm.model.config import cpu_config
    from srwm.model.factory import build_model
    from srwm.model.losses import srwm_objective
    from srwm.train.validate import ranking_view

    with tempfile.TemporaryDirectory(prefix="windows-bench-") as tmp:
        root = _dataset(args.data, tmp)
        mc = cpu_config()
        cfg = WindowConfig.from_model_config(mc, cache_dir=str(Path(tmp) / "frames"), progress=False)
        t0 = time.perf_counter()
        windows = TrainingWindows(root, cfg)
        t_open = time.perf_counter() - t0
        n_frames = sum(len(p.cols["index"]) for p in windows.parts)

        b = args.batch_size
        sampler = WindowSampler(windows.anchor_table(), batch_size=b, seed=0)
        loader = torch.utils.data.DataLoader(windows, batch_size=b, sampler=sampler, collate_fn=collate_windows,
                                             drop_last=True)

        def epochs():  # a small dataset's epoch is a few batches: go on with the next one
            while True:
                yield from loader

        it = epochs()
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as in a DataLoader worker process (torch gives each one thread)
        batch = next(it)  # warm-up
        t0 = time.perf_counter()
        for _ in range(args.batches):
            batch = next(it)
        t_loader = (time.perf_counter() - t0) / args.batches
        torch.set_num_threads(threads)

        torch.manual_seed(0)
        model = build_model(mc, "srwm")
        model.set_norm_stats(windows.norm_stats)
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=3e-4)

        def step():
            out = model(batch.inputs)
            loss, _ = srwm_objective(*ranking_view(out, batch.labels), role_names=model.role_names)  # as srwm-train
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        for _ in range(2):
            step()
        times = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
        t_step = statistics.median(times)

    ratio = t_step / t_loader
    import os

    print(f"machine            {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    ok = ratio >= TARGET
    print(f"dataset            {root} ({len(windows)} windows, {n_frames} frames)")
    print(f"open + frame cache {t_open:.2f} s (decode once at {cfg.image_size} px; later runs only map it)")
    print(f"loader             {t_loader * 1e3:.1f} ms / batch of {b}  = {b / t_loader:.0f} windows/s  "
          f"({1 / t_loader:.1f} batches/s, 1 process, 1 torch thread as a DataLoader worker has)")
    print(f"train step (cpu)   {t_step * 1e3:.1f} ms (median of {args.steps}; forward + loss + backward + AdamW, "
          f"{torch.get_num_threads()} torch threads)")
    print(f"ratio              {ratio:.1f} loader batches per training step (target >= {TARGET:.0f}): "
          f"{'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
