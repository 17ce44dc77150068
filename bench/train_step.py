"""Training step time and peak memory: SR-WM vs LeWM latent + FM, measured in the same run.

    python bench/train_step.py                       # cpu config, batch 32 (paper's efficiency batch), 1 thread
    python bench/train_step.py --batch 16            # the cpu preset's registered training batch
    python bench/train_step.py --batch 8 --steps 20
    python bench/train_step.py --config paper --device cuda   # where a GPU is present
    python bench/train_step.py --batch 32 --repeats 5 --record outputs/costs/train.cost.parquet

``--record PATH`` (a ``*.cost.parquet``) writes one ``srwm.records.outcomes.TrainCostRecord`` per variant
and repeat, run id ``cost-<variant>`` as Table 7's spec (``data_manifests/tables/table7.toml``)
names them: params, peak training memory (GB), step time (ms: this thread's CPU time on a 1-thread
CPU run, else wall), batch, hardware, precision. An existing file at PATH is merged into, not
replaced: a row with the same (run id, variant, repeat), e.g. written by an inference-latency
bench, keeps its generation / scoring fields and gets the training ones.

One step = srwm-train's step: training forward (history + J future frames, expert chunk +
hard negatives), the eleven losses with all labels present (+ counterfactual terms), backward,
gradient clipping and the trainer's AdamW (``srwm.train.loop.make_optimizer``: fused where the
device has the kernel), on inputs and labels with the training windows' shapes. Each variant runs in a fresh
subprocess so its peak memory is its own: on CPU the peak resident set size above the
process's RSS before the model was built (weights, gradients, optimiser state,
activations); on CUDA ``torch.cuda.max_memory_allocated``. Step time is the median
over the timed steps (wall clock; with one thread also this thread's CPU time, which
excludes preemption by other jobs on a shared machine).
Target (issue 11, paper Table 7: 9.2 vs 8.1 GB = 1.14): SR-WM / LeWM+FM <= 1.3 for
step time and for peak memory. Exits 1 when a target is missed. The default batch is the
paper's efficiency batch (32, appendix Table "Configuration values"); at small batches
the tiny ``cpu`` tensors make per-op overhead dominate, which penalises SR-WM's extra
small modules (entities, binder, gated dynamics) more than their arithmetic.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

TARGET = 1.3
VARIANTS = ("srwm", "lewm_fm")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def labels_like_windows(cfg, b: int, nn: int, seed: int = 0) -> dict:
    """Random labels with every key and shape ``collate_windows`` produces (all masks 1)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    j, L, v, p = cfg.num_segments, cfg.max_leaves, cfg.backbone.num_views, cfg.patches_per_view
    bern = lambda *s: (torch.rand(*s, generator=g) > 0.5).float()  # noqa: E731
    lab = {
        "contact": bern(b, j), "grasp": bern(b, j), "conjunction": bern(b, j),
        "phase": torch.randint(0, cfg.num_phases, (b, j), generator=g), "phase_valid": bern(b, j),
        "establish": bern(b, j, L), "preserve": bern(b, j, L), "fixture_state": bern(b, j, L),
        "fixture_joint": torch.rand(b, j, L, generator=g),
        "target_patch": torch.softmax(torch.randn(b, v * p, generator=g), -1),
        "goal_patch": torch.softmax(torch.randn(b, v * p, generator=g), -1),
        "target_center": torch.rand(b, v, 2, generator=g), "goal_center": torch.rand(b, v, 2, generator=g),
        "leaf_mask": torch.ones(b, L), "mask.action": torch.ones(b, cfg.chunk_len),
        "mask.negative": torch.ones(b, nn), "negative_executed": torch.ones(b, nn),
    }
    for k in ("contact", "grasp", "phase_valid"):
        lab[f"negative.{k}"] = bern(b, nn, j)
    lab["negative.phase"] = torch.randint(0, cfg.num_phases, (b, nn, j), generator=g)
    for k in ("establish", "preserve", "fixture_state"):
        lab[f"negative.{k}"] = bern(b, nn, j, L)
    for k in list(lab):
        if k.startswith(("mask.", "leaf_mask", "negative_executed")):
            continue
        shape = lab[k].shape[:1] if k.endswith("_patch") else lab[k].shape[:2] if k.endswith("_center") else lab[k].shape
        lab[f"mask.{k}"] = torch.ones(shape)
    return lab


def child(args) -> dict:
    """Measure one variant in this process; prints one JSON line."""
    import torch

    torch.set_num_threads(args.threads)
    from srwm.model.config import get_config
    from srwm.model.factory import build_model
    from srwm.inputs import random_inputs
    from srwm.model.losses import srwm_objective
    from srwm.train.validate import ranking_view
    from srwm.train.config import TrainConfig
    from srwm.train.loop import make_optimizer

    device = torch.device(args.device)
    cfg = get_config(args.config)
    inputs = random_inputs(cfg, args.batch, seed=1, num_negatives=args.negatives, num_proposals=0).to(device)
    labels = {k: v.to(device) for k, v in labels_like_windows(cfg, args.batch, args.negatives).items()}
    inputs.leaf_mask = labels["leaf_mask"].bool()
    rss0 = _rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    torch.manual_seed(0)
    model = build_model(cfg, args.variant).to(device).train()
    tcfg = TrainConfig()  # srwm-train's optimiser (groups, fused AdamW where available) and clipping
    opt = make_optimizer(model, tcfg)
    role_names = getattr(model, "role_names", None)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
    wall, cpu = [], []
    for i in range(args.warmup + args.steps):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0, c0 = time.perf_counter(), time.thread_time()
        with amp:
            out = model(inputs)
        out = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out.items()}
        total, _ = srwm_objective(*ranking_view(out, labels), role_names=role_names)  # as srwm-train calls it
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i >= args.warmup:
            wall.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.thread_time() - c0))
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0
    n = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return {"variant": args.variant, "wall_ms": statistics.median(wall), "cpu_ms": statistics.median(cpu),
            "peak_mb": peak, "params": n, "params_trainable": trainable}


def hardware(device: str, threads: int) -> str:
    """What ran it, as the cost records name it (Table 7 refuses mixed hardware)."""
    if device.startswith("cuda"):
        import torch

        return f"cuda: {torch.cuda.get_device_name(torch.device(device))}"
    model = "unknown cpu"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    except OSError:
        pass
    return f"cpu: {model}, {threads} thread(s)"


def write_record(path: str, runs: dict, args, clock: str) -> None:
    """runs: variant -> list of child results (one per repeat) -> TrainCostRecords merged into ``path``."""
    import dataclasses
    from pathlib import Path

    from srwm.records.outcomes import TrainCostRecord, read_costs, write_costs

    hw = hardware(args.device, args.threads)
    precision = "bf16" if args.device.startswith("cuda") else "fp32"
    new = {}
    for variant, reps in runs.items():
        for i, r in enumerate(reps):
            rec = TrainCostRecord(run_id=f"cost-{variant}", variant=variant, repeat=i, params_total=r["params"],
                                  params_trainable=r["params_trainable"], hardware=hw, precision=precision,
                                  train_batch_size=args.batch, peak_train_memory_gb=r["peak_mb"] / 1024,
                                  train_step_ms=r[clock])
            new[rec.key()] = rec
    old = read_costs(path) if Path(path).is_file() else []
    train_fields = ("params_total", "params_trainable", "hardware", "precision", "train_batch_size",
                    "peak_train_memory_gb", "train_step_ms")
    merged = []
    for rec in old:
        if rec.key() in new:
            fresh = new.pop(rec.key())
            rec = dataclasses.replace(rec, **{f: getattr(fresh, f) for f in train_fields})
        merged.append(rec)
    merged += list(new.values())
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_costs(path, merged)
    print(f"wrote {len(runs) * len(next(iter(runs.values())))} train cost record(s) into {path} "
          f"({len(merged)} rows; run ids {', '.join(f'cost-{v}' for v in runs)})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="cpu")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--negatives", type=int, default=4)
    # the median of 6 steps after 2 warm-up steps swung 1.18-1.46 between identical runs on a quiet 2-core
    # machine; 20 steps after 5 gave 1.18-1.24
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=3, help="fresh subprocess measurements per variant (Table 7: 5)")
    p.add_argument("--record", default=None, help="merge TrainCostRecords into this *.cost.parquet")
    p.add_argument("--variant", default=None, help=argparse.SUPPRESS)  # child mode
    args = p.parse_args(argv)
    if args.variant:
        print(json.dumps(child(args)))
        return 0
    if args.record and not args.record.endswith(".cost.parquet"):
        p.error(f"--record {args.record}: a cost record file must be named *.cost.parquet")
    runs = {v: [] for v in VARIANTS}
    for _ in range(args.repeats):
        for v in VARIANTS:  # interleaved, so a load change on a shared machine hits both alike
            cmd = [sys.executable, __file__, "--variant", v] + [f"--{k}={getattr(args, k)}" for k in
                                                                 ("config", "batch", "negatives", "steps", "warmup", "threads", "device")]
            r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
            if r.returncode:
                print(r.stderr, file=sys.stderr)
                return 2
            runs[v].append(json.loads(r.stdout.strip().splitlines()[-1]))
    # one figure per variant: the median over repeats of each measurement
    res = {v: {k: (statistics.median(x[k] for x in reps) if isinstance(reps[0][k], float) else reps[0][k])
               for k in reps[0]} for v, reps in runs.items()}
    s, b = res["srwm"], res["lewm_fm"]
    mem_unit = "MB peak GPU allocated" if args.device.startswith("cuda") else "MB peak RSS above pre-build"
    print(f"train step, config {args.config}, batch {args.batch}, {args.negatives} negatives, device {args.device}, "
          f"{args.threads} thread(s), median of {args.steps} steps" + (f", median of {args.repeats} repeats" if args.repeats > 1 else ""))
    print(f"{'':10s} {'params':>10s} {'wall ms':>9s} {'cpu ms':>9s} {'memory':>9s}")
    for name, r in (("SR-WM", s), ("LeWM+FM", b)):
        print(f"{name:10s} {r['params'] / 1e6:9.3f}M {r['wall_ms']:9.1f} {r['cpu_ms']:9.1f} {r['peak_mb']:9.1f}  ({mem_unit})")
    clock = "cpu_ms" if args.device == "cpu" and args.threads == 1 else "wall_ms"
    ratios = {"step time": s[clock] / b[clock], "peak memory": s["peak_mb"] / max(b["peak_mb"], 1e-6)}
    missed = []
    for k, r in ratios.items():
        ok = r <= TARGET
        print(f"ratio SR-WM / LeWM+FM {k} ({clock if k == 'step time' else 'memory'}): {r:.3f}  "
              f"target <= {TARGET}  {'ok' if ok else 'MISSED'}")
        missed += [] if ok else [k]
    print(f"wall-clock step time ratio: {s['wall_ms'] / b['wall_ms']:.3f} (paper Table 7 memory: 9.2 / 8.1 GB = 1.14)")
    if args.record:
        write_record(args.record, runs, args, clock)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
