"""Per-replan inference latency at K candidates: SR-WM vs LeWM latent + FM, measured in the same run.

    python bench/inference_latency.py                 # cpu and paper configs, K=4, 1 thread
    python bench/inference_latency.py --config cpu --repeats 100
    python bench/inference_latency.py --device cuda   # where a GPU is present

Stages per replan (batch size 1, T history frames, 2 views):
  encode   = Z_t from the observation (backbone + state construction)
  generate = K chunks from the FM head (one batched call, configured Euler steps)
  score    = K rollouts over J segments + semantic heads + selector (+ u_k, j_k)
  total    = the three in sequence (one full ``replan``)
Targets (issue 5): generate ratio SR-WM / LeWM+FM <= 1.1, score ratio <= 1.6,
``cpu`` config total <= 50 ms.
"""

from __future__ import annotations

import argparse
import statistics
import time
from types import MappingProxyType

import torch

from srwm.model.config import get_config
from srwm.model.factory import build_model
from srwm.model.inputs import random_inputs

TARGETS = MappingProxyType({"generate": 1.1, "score": 1.6})
CPU_TOTAL_MS = 50.0
STAGES = ("encode", "generate", "score", "total")


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_replan(model, inputs, k, steps, device):
    """One replan, stage by stage; returns ms per stage."""
    out = {}
    _sync(device)
    t0 = time.perf_counter()
    enc = model.encode(inputs)
    _sync(device)
    t1 = time.perf_counter()
    cands = model.generate(enc, k, steps)
    _sync(device)
    t2 = time.perf_counter()
    sel, _, _ = model.score(enc, cands)
    sel.best.tolist()  # forces the selection result, like a controller would
    _sync(device)
    t3 = time.perf_counter()
    out["encode"], out["generate"], out["score"], out["total"] = (
        1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2), 1e3 * (t3 - t0),
    )
    return out


def bench_config(name, k, warmup, repeats, device, dtype, steps=None):
    cfg = get_config(name)
    torch.manual_seed(0)
    models = {v: build_model(cfg, v).to(device=device, dtype=dtype).eval() for v in ("srwm", "lewm_fm")}
    inputs = random_inputs(cfg, batch_size=1, training=False, num_proposals=0).to(device)
    inputs.state = inputs.state.to(dtype)
    times = {v: {s: [] for s in STAGES} for v in models}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            order = list(models) if i % 2 == 0 else list(models)[::-1]
            for v in order:  # interleaved, alternating order, so both see the same machine load
                r = time_replan(models[v], inputs, k, steps, device)
                if i >= warmup:
                    for s in STAGES:
                        times[v][s].append(r[s])
    return cfg, times


def report(name, cfg, times, k, device, threads):
    med = {v: {s: statistics.median(x) for s, x in d.items()} for v, d in times.items()}
    best = {v: {s: min(x) for s, x in d.items()} for v, d in times.items()}
    sd = {v: {s: (statistics.stdev(x) if len(x) > 1 else 0.0) for s, x in d.items()} for v, d in times.items()}
    n = len(times["srwm"]["total"])
    steps = cfg.flow.sample_steps
    print(f"\n== config {name}: K={k}, {steps} Euler steps, H={cfg.chunk_len}, J={cfg.num_segments}, "
          f"T={cfg.history}, {cfg.backbone.num_views} views at {cfg.backbone.image_size}px; "
          f"device {device}, {threads} thread(s); median ± std of {n} replans (ms)")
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
        ok &= report(name, cfg, times, args.candidates, device, args.threads)
    print("\nall targets met" if ok else "\nsome targets missed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
