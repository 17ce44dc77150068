"""Per-replan inference latency at K candidates: SR-WM vs LeWM latent + FM, measured in the same run.

    python bench/inference_latency.py                 # cpu and paper configs, K=4, 1 thread
    python bench/inference_latency.py --config cpu --repeats 100
    python bench/inference_latency.py --device cuda   # where a GPU is present

Stages per replan (batch size 1, T history frames, 2 views):
  encode   = Z_t from the observation (backbone + state construction)
  generate = K chunks from the FM head (one batched call, configured Euler steps)
  score    = K rollouts over J segments + semantic heads + selector (+ u_k, j_k)
  total    = the three in sequence (one full ``replan``)
Both the wall clock and, for single-threaded CPU runs, this thread's CPU time are
reported: on a machine shared with other jobs the wall clock includes preemption.
Targets (issue 5): generate ratio SR-WM / LeWM+FM <= 1.1, score ratio <= 1.6,
``cpu`` config total <= 50 ms.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from types import MappingProxyType

import torch

from srwm.model.config import get_config
from srwm.model.factory import build_model
from srwm.inputs import random_inputs

TARGETS = MappingProxyType({"generate": 1.1, "score": 1.6})
CPU_TOTAL_MS = 50.0
STAGES = ("encode", "generate", "score", "total")
CLOCKS = ("wall", "cpu")


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_replan(model, inputs, k, steps, device):
    """One replan, stage by stage; returns {clock: {stage: ms}} for the wall clock and this
    thread's CPU time (with one torch thread the CPU clock excludes time spent preempted by
    other processes on a shared machine; it is meaningless for GPU runs)."""
    marks = []

    def mark():
        _sync(device)
        marks.append((time.perf_counter(), time.thread_time()))

    mark()
    enc = model.encode(inputs)
    mark()
    cands = model.generate(enc, k, steps)
    mark()
    sel, _, _ = model.score(enc, cands)
    sel.best.tolist()  # forces the selection result, like a controller would
    mark()
    out = {}
    for c, clock in enumerate(CLOCKS):
        t = [m[c] for m in marks]
        out[clock] = {
            "encode": 1e3 * (t[1] - t[0]), "generate": 1e3 * (t[2] - t[1]),
            "score": 1e3 * (t[3] - t[2]), "total": 1e3 * (t[3] - t[0]),
        }
    return out


def bench_config(name, k, warmup, repeats, device, dtype, steps=None):
    cfg = get_config(name)
    torch.manual_seed(0)
    models = {v: build_model(cfg, v).to(device=device, dtype=dtype).eval() for v in ("srwm", "lewm_fm")}
    inputs = random_inputs(cfg, batch_size=1, training=False, num_proposals=0).to(device)
    inputs.state = inputs.state.to(dtype)
    times = {c: {v: {s: [] for s in STAGES} for v in models} for c in CLOCKS}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            order = list(models) if i % 2 == 0 else list(models)[::-1]
            for v in order:  # interleaved, alternating order, so both see the same machine load
                r = time_replan(models[v], inputs, k, steps, device)
                if i >= warmup:
                    for c in CLOCKS:
                        for s in STAGES:
                            times[c][v][s].append(r[c][s])
    return cfg, times


def report(name, cfg, times, k, device, threads, clock="wall"):
    med = {v: {s: statistics.median(x) for s, x in d.items()} for v, d in times.items()}
    best = {v: {s: min(x) for s, x in d.items()} for v, d in times.items()}
    sd = {v: {s: (statistics.stdev(x) if len(x) > 1 else 0.0) for s, x in d.items()} for v, d in times.items()}
    n = len(times["srwm"]["total"])
    steps = cfg.flow.sample_steps
    print(f"\n== config {name}: K={k}, {steps} Euler steps, H={cfg.chunk_len}, J={cfg.num_segments}, "
          f"T={cfg.history}, {cfg.backbone.num_views} views at {cfg.backbone.image_size}px; "
          f"device {device}, {threads} thread(s); {clock} clock; median ± std of {n} replans (ms)")
    print(f"  {'stage':<10s}{'SR-WM':>18s}{'LeWM+FM':>18s}{'ratio':>8s}{'min SR':>9s}{'min LeWM':>9s}{'ratio':>7s}  target (on medians)")
    ok = True
    for s in STAGES:
        a, b = med["srwm"][s], med["lewm_fm"][s]
        ratio = a / b if b > 0 else float("nan")
        tgt = ""
        if s in TARGETS:
            passed = ratio <= TARGETS[s]
            ok &= passed
            tgt = f"<= {TARGETS[s]}  {'PASS' if passed else 'FAIL'}"
        if s == "total" and name == "cpu":
            passed = a <= CPU_TOTAL_MS
            ok &= passed
            tgt = f"SR-WM <= {CPU_TOTAL_MS:.0f} ms  {'PASS' if passed else 'FAIL'}"
        ma, mb = best["srwm"][s], best["lewm_fm"][s]
        print(
            f"  {s:<10s}{a:10.2f} ±{sd['srwm'][s]:6.2f}{b:10.2f} ±{sd['lewm_fm'][s]:6.2f}{ratio:8.2f}"
            f"{ma:9.2f}{mb:9.2f}{ma / mb:7.2f}  {tgt}"
        )
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", action="append", choices=["cpu", "paper"], help="repeatable; default both")
    ap.add_argument("-k", "--candidates", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=None, help="default 20 (cpu) / 3 (paper on CPU) / 100 (GPU)")
    ap.add_argument("--repeats", type=int, default=None, help="default 50 (cpu) / 20 (paper on CPU) / 100 (GPU)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 keeps a shared machine fair)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    ok = True
    for name in args.config or ["cpu", "paper"]:
        heavy = name == "paper" and device.type == "cpu"
        warm = args.warmup if args.warmup is not None else (3 if heavy else (100 if device.type == "cuda" else 20))
        reps = args.repeats if args.repeats is not None else (20 if heavy else (100 if device.type == "cuda" else 50))
        cfg, times = bench_config(name, args.candidates, warm, reps, device, dtype)
        ok &= report(name, cfg, times["wall"], args.candidates, device, args.threads, "wall")
        if device.type == "cpu" and args.threads == 1:
            report(name, cfg, times["cpu"], args.candidates, device, args.threads, "thread CPU-time (excludes preemption)")
    if hasattr(os, "getloadavg"):
        print(f"\nload average (1 min) at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print("all wall-clock targets met" if ok else "some wall-clock targets missed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
