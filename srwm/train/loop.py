"""The training loop on HF Accelerate: one process on a CPU, DDP under ``accelerate launch``.

Per optimiser step: a global batch of ``batch_size x num_processes`` window indices from
the pool-mixing ``WindowSampler`` (each rank takes its contiguous slice), the training
forward under bf16 autocast where the device has it, the eleven losses (+ counterfactual
terms) in float32 with SIGReg over the global batch, clip, AdamW, warmup + cosine LR.
Randomness of a step is seeded from (seed, step, rank), so a resumed run draws exactly
what the uninterrupted one drew. Each epoch (and every ``val_every_steps``): validation on
the val split, a checkpoint, acceptance. SIGINT / SIGTERM finish the current step and
write a resumable checkpoint; a non-finite loss stops with an error naming step and term.
"""

from __future__ import annotations

import contextlib
import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file
from tqdm import tqdm

from srwm.atomic import atomic_write_text
from srwm.confio import sha256_file
from srwm.model.config import get_config
from srwm.model.factory import build_model
from srwm.model.losses import srwm_objective
from srwm.records import checkpoint as ck

from .acceptance import Acceptance
from .config import TrainConfig, with_defaults
from .data import RunData, data_manifest_hashes, load_data
from .logs import RunLog
from .records_io import write_validation_row
from .sigreg_dist import GlobalSigReg
from .validate import apply_action_mask, batch_inputs, float_outputs, validate

#: config fields that may change when a run is resumed (stopping criteria and where it runs)
RESUMABLE_CHANGES = ("max_steps", "max_minutes", "epochs", "device", "num_workers", "precision", "keep_every",
                     "keep_last", "plot_every_s", "num_threads")


class NonFiniteLoss(RuntimeError):
    pass


@dataclass
class TrainResult:
    status: str  # finished | time_limit | interrupted
    step: int
    run_dir: Path
    last_checkpoint: Path | None
    selected_step: int | None
    curves: Path | None
    last_val: dict | None


def make_accelerator(cfg: TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    cpu = cfg.device == "cpu" or (cfg.device == "auto" and not torch.cuda.is_available())
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: no CUDA device is available")
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and not cpu and torch.cuda.is_bf16_supported())
    return Accelerator(cpu=cpu, mixed_precision="bf16" if bf16 else "no",
                       kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])


def lr_lambda(cfg: TrainConfig):
    """A plain function (LambdaLR saves no state for functions): ``TrainConfig.lr_factor``."""
    def f(step: int) -> float:
        return cfg.lr_factor(step)
    return f


#: devices with torch's fused AdamW kernel
FUSED_ADAMW_DEVICES = ("cpu", "cuda")


def make_optimizer(model, cfg: TrainConfig):
    """AdamW with decay / no-decay groups; the fused kernel where the parameters' device has it: the
    same update as the per-tensor loop (to rounding), in one kernel call per tensor instead of about
    ten Python-dispatched ops -- SR-WM has ~430 parameter tensors, so the loop cost 18 ms a step at
    the cpu config, the fused step 4 ms. A resumed run keeps the setting its checkpoint was saved with."""
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.dim() < 2 or "embed" in n or n.endswith("queries") else decay).append(p)
    fused = all(p.device.type in FUSED_ADAMW_DEVICES and p.is_floating_point() for p in decay + no_decay)
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=cfg.betas,
                             fused=fused or None)


class _Stop:
    """SIGINT / SIGTERM set a flag; the loop checkpoints after the current step."""

    def __init__(self):
        self.signal = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        self.signal = signal.Signals(signum).name

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _check_config(run_dir: Path, cfg: TrainConfig, resume: bool) -> None:
    path = run_dir / "train_config.json"
    if resume and path.exists():
        # fields added since the run was written read as their defaults (e.g. lr_floor)
        old = with_defaults(json.loads(path.read_text())["config"], TrainConfig().to_dict())
        new = cfg.to_dict()
        diff = {k: (old.get(k), v) for k, v in new.items() if k not in RESUMABLE_CHANGES and old.get(k) != v}
        if diff:
            raise ValueError(f"{path}: --resume with a different train config (saved, now): {diff}")
    atomic_write_text(path, json.dumps({"config": cfg.to_dict(), "sha256": cfg.sha256(),
                                        "acceptance_sha256": cfg.acceptance.sha256()}, indent=2) + "\n")


def train(cfg: TrainConfig, run_dir: str | Path, resume: bool = False, log=print) -> TrainResult:
    acc = make_accelerator(cfg)
    if cfg.num_threads > 0 and acc.device.type == "cpu":
        torch.set_num_threads(cfg.num_threads)
    run_dir = Path(run_dir)
    main = acc.is_main_process
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        _check_config(run_dir, cfg, resume)
    acc.wait_for_everyone()
    device, rank, world = acc.device, acc.process_index, acc.num_processes

    model_cfg = get_config(cfg.model)
    data: RunData = load_data(cfg, model_cfg, world, progress=main)
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = build_model(model_cfg, cfg.variant)
    model.set_norm_stats(data.norm_stats)
    model.to(device)
    opt = make_optimizer(model, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    weights = cfg.weights()
    sig = GlobalSigReg(cfg.sigreg_projections, cfg.seed)
    accept = Acceptance(cfg.acceptance, split=cfg.val_split)

    step, consumed, last_ckpt = 0, None, None
    last = run_dir / ck.CHECKPOINTS / "last"
    if resume and last.exists():
        last_ckpt = last.resolve()
        sd = load_file(str(last_ckpt / ck.PRETRAINED / ck.WEIGHTS_NAME))
        model.load_state_dict(sd)
        st = ck.load_training_state(last_ckpt, opt, sched)
        data.sampler.load_state_dict(st["sampler"])
        step = int(st["training"]["step"])
        accept = Acceptance.read(run_dir, cfg.acceptance)
        accept.split = cfg.val_split
        accept.verdicts = [v for v in accept.verdicts if v.step <= step]
        if main:
            log(f"resumed from {last_ckpt} at step {step} (epoch {data.sampler.epoch}, position {data.sampler.position})")
    elif resume and main:
        log(f"--resume: no checkpoint under {run_dir}; starting fresh")
    runlog = RunLog(run_dir, step if (resume and last_ckpt) else None) if main else None

    model, opt = acc.prepare(model, opt)
    raw = acc.unwrap_model(model)
    role_names = getattr(raw, "role_names", None)
    extra = {"data_manifest_hashes": data_manifest_hashes(cfg.data), "train_config_sha256": cfg.sha256(),
             "train_config": cfg.to_dict(), "table4": cfg.table4}
    t0, status, last_val = time.monotonic(), "finished", None
    last_plot = [float("-inf")]  # when curves.png was last drawn (the first validation draws it)
    bar = tqdm(total=cfg.max_steps, initial=step, disable=not main, dynamic_ncols=True, desc=f"train {cfg.variant}")

    def save(tag: str) -> Path | None:
        nonlocal last_ckpt
        if main:
            last_ckpt = ck.save_checkpoint(
                run_dir, step, raw, cfg.variant, data.vocabulary, data.norm_stats, {**extra, "step": step, "tag": tag},
                opt, sched, data.sampler_state(consumed), {"epoch": data.sampler.epoch})
            _prune(run_dir, cfg.keep_last, accept, cfg.keep_every)
        acc.wait_for_everyone()
        return last_ckpt

    def evaluate(epoch: int) -> None:
        nonlocal last_val
        if main and data.val is not None:
            tv = time.monotonic()
            m = validate(raw, data.val_loader(), weights, device, acc.autocast, cfg.seed, cfg.val_max_windows)
            last_val = {"step": step, "epoch": epoch, **{k: v for k, v in m.items() if k != "losses"},
                        "val_losses": m["losses"]}
            tc = time.monotonic()
            ckpt = save("validation")
            verdict = accept.judge(step, last_val, ckpt / ck.PRETRAINED)
            accept.write(run_dir)
            last_val.update(eligible=verdict.eligible, reasons=verdict.reasons)
            sel = accept.selected()
            write_validation_row(run_dir, cfg, step, epoch, m, sha256_file(ckpt / ck.PRETRAINED / ck.WEIGHTS_NAME),
                                 None if sel is None else sel.step)
            tp = time.monotonic()
            if tp - last_plot[0] >= cfg.plot_every_s:
                runlog.plot(run_dir / "curves.png")
                last_plot[0] = time.monotonic()
            # where a validation's wall time goes (bench/train_wall.py reads these)
            last_val.update(validate_s=round(tc - tv, 3), checkpoint_s=round(tp - tc, 3),
                            plot_s=round(time.monotonic() - tp, 3), seconds=round(time.monotonic() - t0, 3))
            runlog.log_val(last_val)
            bar.write(_val_line(last_val))
        else:
            save("epoch")

    with _Stop() as stop:
        done = step >= cfg.max_steps
        while not done:
            epoch = data.sampler.epoch
            if cfg.epochs is not None and epoch >= cfg.epochs:
                break
            batches, consumed = data.epoch_batches(rank)
            t_wait = time.monotonic()
            for idx_batch, batch in batches:
                t_batch = time.monotonic()
                torch.manual_seed(cfg.seed * 1_000_003 + step * 7919 + rank)
                batch = batch.to(device)
                sig.step = step
                model.train()
                with acc.autocast():
                    out = model(batch_inputs(batch), repair_prob=cfg.repair_prob)
                out = apply_action_mask(float_outputs(out), batch.labels)
                total, terms = srwm_objective(out, batch.labels, weights, role_names, sigreg_fn=sig)
                bad = [k for k, v in terms.items() if not bool(torch.isfinite(v.detach()))]
                if bad or not bool(torch.isfinite(total.detach())):
                    named = [k for k in bad if "." not in k] or bad or ["total"]  # the terms, not their group sums
                    save("non_finite")
                    raise NonFiniteLoss(f"step {step}: non-finite loss term(s) {named} "
                                        f"({', '.join(f'{k}={float(terms[k].detach())}' for k in named if k in terms)}); "
                                        f"the weights that produced it are saved in {last_ckpt}")
                opt.zero_grad(set_to_none=True)
                acc.backward(total)
                if cfg.grad_clip:
                    acc.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                step += 1
                consumed += len(idx_batch) * world
                if main:
                    # data_s: waiting for the loader's batch; compute_s: forward, losses, backward, step
                    row = {"step": step, "epoch": epoch, "lr": sched.get_last_lr()[0], "total": float(total.detach()),
                           **{k: float(v.detach()) for k, v in terms.items()}, "seconds": round(time.monotonic() - t0, 3),
                           "data_s": round(t_batch - t_wait, 4), "compute_s": round(time.monotonic() - t_batch, 4)}
                    if step % cfg.log_every == 0 or step == 1:
                        runlog.log_train(row)
                    runlog.log_batch({"step": step, **{k: batch.meta[k] for k in ("pool", "dataset", "episode_index",
                                                                               "frame_index", "source_episode")
                                                      if k in batch.meta}})
                    bar.set_postfix(loss=f"{row['total']:.3f}", act=f"{row['act']:.3f}",
                                    sem=f"{row['group.sem']:.3f}", shuf=f"{row['shuf']:.3f}")
                    bar.update(1)
                # every rank must stop at the same step (a signal may reach one rank, clocks differ)
                flags = torch.tensor([stop.signal is not None,
                                      cfg.max_minutes is not None and time.monotonic() - t0 >= 60 * cfg.max_minutes],
                                     dtype=torch.float32, device=device)
                if world > 1:
                    flags = acc.reduce(flags, reduction="sum")
                if flags[0] > 0:
                    status = "interrupted"
                    stop.signal = stop.signal or "a signal on another rank"
                elif flags[1] > 0:
                    status = "time_limit"
                if status != "finished" or step >= cfg.max_steps:
                    done = True
                    break
                if cfg.val_every_steps and step % cfg.val_every_steps == 0:
                    evaluate(epoch)
                t_wait = time.monotonic()
            else:
                consumed = None  # epoch finished: the sampler is at the next epoch's start
                evaluate(epoch)
                continue
            break
    # the end of a run: validated + checkpointed (an interrupt writes a resumable checkpoint only)
    if status == "interrupted":
        save(f"interrupted by {stop.signal}")
        if main:
            bar.write(f"interrupted by {stop.signal} at step {step}: resumable checkpoint {last_ckpt}")
    elif not (last_val and last_val["step"] == step):
        evaluate(data.sampler.epoch)
    bar.close()
    curves = runlog.plot(run_dir / "curves.png") if main else None
    sel = accept.selected()
    return TrainResult(status, step, run_dir, last_ckpt, None if sel is None else sel.step, curves, last_val)


def _val_line(v: dict) -> str:
    f = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    return (f"val step {v['step']}: rank_acc {f(v.get('rank_acc'))} (kinematic {f(v.get('kinematic_rank_acc'))}) "
            f"shuffle_gap {f(v.get('shuffle_gap'))} "
            f"binding {f(v.get('binding_acc'))} role_err {f(v.get('role_error'))} "
            f"rel_auroc {f(v.get('relation_auroc'))} phase_f1 {f(v.get('phase_macro_f1'))} "
            f"fm_err {f(v.get('fm_action_error'))} pairs {v.get('n_pairs')} "
            f"{'eligible' if v.get('eligible') else 'NOT eligible: ' + '; '.join(v.get('reasons', []))}")


def _prune(run_dir: Path, keep_last: int, accept: Acceptance, keep_every: int = 0) -> None:
    """Delete old checkpoints beyond the last ``keep_last``, never the selected one, ``last``, or a
    step that is a multiple of ``keep_every``."""
    if keep_last <= 0:
        return
    root = run_dir / ck.CHECKPOINTS
    steps = sorted(int(p.name) for p in root.iterdir() if p.is_dir() and not p.is_symlink() and p.name.isdigit())
    sel = accept.selected()
    keep = set(steps[-keep_last:]) | ({sel.step} if sel else set())
    if keep_every > 0:
        keep |= {s for s in steps if s % keep_every == 0}
    import shutil

    for s in steps:
        if s not in keep:
            shutil.rmtree(ck.step_dir(run_dir, s), ignore_errors=True)
