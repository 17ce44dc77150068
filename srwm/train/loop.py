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
from .validate import apply_action_mask, batch_inputs, float_outputs, ranking_view, validate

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


class Trainer:
    """One training run: set up (or resumed) in ``__init__``, driven by ``run()``. Each part is a method
    (``resume``, ``step``, ``validate_and_select``, ``save``, ``should_stop``); the run's state is
    ``step``, ``consumed`` (draws of the current epoch, None at an epoch's end), ``last_ckpt``, ``last_val``."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, resume: bool = False, log=print):
        self.cfg, self.log = cfg, log
        self.acc = acc = make_accelerator(cfg)
        if cfg.num_threads > 0 and acc.device.type == "cpu":
            torch.set_num_threads(cfg.num_threads)
        self.run_dir = run_dir = Path(run_dir)
        self.main = acc.is_main_process
        if self.main:
            run_dir.mkdir(parents=True, exist_ok=True)
            _check_config(run_dir, cfg, resume)
        acc.wait_for_everyone()
        self.device, self.rank, self.world = acc.device, acc.process_index, acc.num_processes

        model_cfg = get_config(cfg.model)
        self.data: RunData = load_data(cfg, model_cfg, self.world, progress=self.main)
        torch.manual_seed(cfg.seed)  # identical initial weights on every rank
        model = build_model(model_cfg, cfg.variant)
        model.set_norm_stats(self.data.norm_stats)
        self.norm_stats, init = self.data.norm_stats, None
        if cfg.init_from:  # its weights and normalisation buffers; the saved config.json then says them too
            self.norm_stats, init = initial_weights(cfg, model_cfg, self.data.vocabulary, model)
        model.to(self.device)
        opt = make_optimizer(model, cfg)
        self.sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
        self.weights = cfg.weights()
        self.sig = GlobalSigReg(cfg.sigreg_projections, cfg.seed)
        self.accept = Acceptance(cfg.acceptance, split=cfg.val_split)
        self.step, self.consumed, self.last_ckpt, self.last_val = 0, None, None, None
        if resume:
            self.resume(model, opt)
        self.runlog = RunLog(run_dir, self.step if (resume and self.last_ckpt) else None) if self.main else None

        self.model, self.opt = acc.prepare(model, opt)
        self.raw = acc.unwrap_model(self.model)
        self.role_names = getattr(self.raw, "role_names", None)
        self.extra = {"data_manifest_hashes": data_manifest_hashes(cfg.data), "train_config_sha256": cfg.sha256(),
                      "train_config": cfg.to_dict(), "table4": cfg.table4, **({"init_from": init} if init else {})}
        self.t0, self.status = time.monotonic(), "finished"
        self.last_plot = float("-inf")  # when curves.png was last drawn (the first validation draws it)
        self.bar = tqdm(total=cfg.max_steps, initial=self.step, disable=not self.main, dynamic_ncols=True,
                        desc=f"train {cfg.variant}")

    def resume(self, model, opt) -> None:
        """Weights, optimiser, scheduler, sampler position and acceptance verdicts of ``checkpoints/last``."""
        last = self.run_dir / ck.CHECKPOINTS / "last"
        if not last.exists():
            if self.main:
                self.log(f"--resume: no checkpoint under {self.run_dir}; starting fresh")
            return
        self.last_ckpt = last.resolve()
        model.load_state_dict(load_file(str(self.last_ckpt / ck.PRETRAINED / ck.WEIGHTS_NAME)))
        st = ck.load_training_state(self.last_ckpt, opt, self.sched)
        self.data.sampler.load_state_dict(st["sampler"])
        self.step = int(st["training"]["step"])
        self.accept = Acceptance.read(self.run_dir, self.cfg.acceptance)
        self.accept.split = self.cfg.val_split
        self.accept.verdicts = [v for v in self.accept.verdicts if v.step <= self.step]
        if self.main:
            s = self.data.sampler
            self.log(f"resumed from {self.last_ckpt} at step {self.step} (epoch {s.epoch}, position {s.position})")

    def save(self, tag: str) -> Path | None:
        """A resumable checkpoint of the current step (the main process writes; every rank waits)."""
        if self.main:
            d, cfg = self.data, self.cfg
            self.last_ckpt = ck.save_checkpoint(
                self.run_dir, self.step, self.raw, cfg.variant, d.vocabulary, self.norm_stats,
                {**self.extra, "step": self.step, "tag": tag}, self.opt, self.sched, d.sampler_state(self.consumed),
                {"epoch": d.sampler.epoch})
            _prune(self.run_dir, cfg.keep_last, self.accept, cfg.keep_every)
        self.acc.wait_for_everyone()
        return self.last_ckpt

    def validate_and_select(self, epoch: int) -> None:
        """Validation metrics, a checkpoint, its acceptance verdict and validation record (without val
        data: a checkpoint only)."""
        cfg = self.cfg
        if not (self.main and self.data.val is not None):
            self.save("epoch")
            return
        tv = time.monotonic()
        m = validate(self.raw, self.data.val_loader(), self.weights, self.device, self.acc.autocast, cfg.seed,
                     cfg.val_max_windows, cfg.blind_images)
        val = {"step": self.step, "epoch": epoch, **{k: v for k, v in m.items() if k != "losses"},
               "val_losses": m["losses"]}
        self.last_val = val
        tc = time.monotonic()
        ckpt = self.save("validation")
        verdict = self.accept.judge(self.step, val, ckpt / ck.PRETRAINED)
        self.accept.write(self.run_dir)
        val.update(eligible=verdict.eligible, reasons=verdict.reasons)
        sel = self.accept.selected()
        write_validation_row(self.run_dir, cfg, self.step, epoch, m, sha256_file(ckpt / ck.PRETRAINED / ck.WEIGHTS_NAME),
                             None if sel is None else sel.step)
        tp = time.monotonic()
        if tp - self.last_plot >= cfg.plot_every_s:
            self.runlog.plot(self.run_dir / "curves.png")
            self.last_plot = time.monotonic()
        # where a validation's wall time goes (bench/train_wall.py reads these)
        val.update(validate_s=round(tc - tv, 3), checkpoint_s=round(tp - tc, 3),
                   plot_s=round(time.monotonic() - tp, 3), seconds=round(time.monotonic() - self.t0, 3))
        self.runlog.log_val(val)
        self.bar.write(_val_line(val))

    def train_step(self, batch, n_drawn: int, epoch: int, t_wait: float) -> None:
        """One optimiser step on ``batch`` (``n_drawn`` draws of this rank), logged."""
        cfg, t_batch = self.cfg, time.monotonic()
        torch.manual_seed(cfg.seed * 1_000_003 + self.step * 7919 + self.rank)
        batch = batch.to(self.device)
        self.sig.step = self.step
        self.model.train()
        with self.acc.autocast():
            out = self.model(batch_inputs(batch, cfg.blind_images), repair_prob=cfg.repair_prob)
        out = apply_action_mask(float_outputs(out), batch.labels)
        total, terms = srwm_objective(*ranking_view(out, batch.labels), self.weights, self.role_names,
                                      sigreg_fn=self.sig)
        bad = [k for k, v in terms.items() if not bool(torch.isfinite(v.detach()))]
        if bad or not bool(torch.isfinite(total.detach())):
            named = [k for k in bad if "." not in k] or bad or ["total"]  # the terms, not their group sums
            self.save("non_finite")
            raise NonFiniteLoss(f"step {self.step}: non-finite loss term(s) {named} "
                                f"({', '.join(f'{k}={float(terms[k].detach())}' for k in named if k in terms)}); "
                                f"the weights that produced it are saved in {self.last_ckpt}")
        self.opt.zero_grad(set_to_none=True)
        self.acc.backward(total)
        if cfg.grad_clip:
            self.acc.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        self.sched.step()
        self.step += 1
        self.consumed += n_drawn * self.world
        if not self.main:
            return
        # data_s: waiting for the loader's batch; compute_s: forward, losses, backward, step
        row = {"step": self.step, "epoch": epoch, "lr": self.sched.get_last_lr()[0], "total": float(total.detach()),
               **{k: float(v.detach()) for k, v in terms.items()}, "seconds": round(time.monotonic() - self.t0, 3),
               "data_s": round(t_batch - t_wait, 4), "compute_s": round(time.monotonic() - t_batch, 4)}
        if self.step % cfg.log_every == 0 or self.step == 1:
            self.runlog.log_train(row)
        self.runlog.log_batch({"step": self.step, **{k: batch.meta[k] for k in (
            "pool", "dataset", "episode_index", "frame_index", "source_episode") if k in batch.meta}})
        self.bar.set_postfix(loss=f"{row['total']:.3f}", act=f"{row['act']:.3f}",
                             sem=f"{row['group.sem']:.3f}", shuf=f"{row['shuf']:.3f}")
        self.bar.update(1)

    def should_stop(self, stop: _Stop) -> bool:
        """After a step: a signal, the time limit or max_steps (sets ``status``). Every rank must stop at
        the same step (a signal may reach one rank, clocks differ), so the flags are summed over ranks."""
        cfg = self.cfg
        flags = torch.tensor([stop.signal is not None,
                              cfg.max_minutes is not None and time.monotonic() - self.t0 >= 60 * cfg.max_minutes],
                             dtype=torch.float32, device=self.device)
        if self.world > 1:
            flags = self.acc.reduce(flags, reduction="sum")
        if flags[0] > 0:
            self.status = "interrupted"
            stop.signal = stop.signal or "a signal on another rank"
        elif flags[1] > 0:
            self.status = "time_limit"
        return self.status != "finished" or self.step >= cfg.max_steps

    def run_epoch(self, epoch: int, stop: _Stop) -> bool:
        """The current epoch's remaining batches; True when the run stops inside it."""
        batches, self.consumed = self.data.epoch_batches(self.rank)
        t_wait = time.monotonic()
        for idx_batch, batch in batches:
            self.train_step(batch, len(idx_batch), epoch, t_wait)
            if self.should_stop(stop):
                return True
            if self.cfg.val_every_steps and self.step % self.cfg.val_every_steps == 0:
                self.validate_and_select(epoch)
            t_wait = time.monotonic()
        return False

    def run(self) -> TrainResult:
        cfg = self.cfg
        with _Stop() as stop:
            while self.step < cfg.max_steps:
                epoch = self.data.sampler.epoch
                if cfg.epochs is not None and epoch >= cfg.epochs:
                    break
                if self.run_epoch(epoch, stop):
                    break
                self.consumed = None  # epoch finished: the sampler is at the next epoch's start
                self.validate_and_select(epoch)
        # the end of a run: validated + checkpointed (an interrupt writes a resumable checkpoint only)
        if self.status == "interrupted":
            self.save(f"interrupted by {stop.signal}")
            if self.main:
                self.bar.write(f"interrupted by {stop.signal} at step {self.step}: resumable checkpoint {self.last_ckpt}")
        elif not (self.last_val and self.last_val["step"] == self.step):
            self.validate_and_select(self.data.sampler.epoch)
        self.bar.close()
        curves = self.runlog.plot(self.run_dir / "curves.png") if self.main else None
        sel = self.accept.selected()
        return TrainResult(self.status, self.step, self.run_dir, self.last_ckpt, None if sel is None else sel.step,
                           curves, self.last_val)


def initial_weights(cfg: TrainConfig, model_cfg, vocabulary, model) -> tuple[dict, dict]:
    """Load ``cfg.init_from``'s weights (normalisation buffers included) into ``model`` -> (its norm stats,
    {path, step, checkpoint_sha256} for the run's provenance). ValueError naming the checkpoint when it is
    another variant, model config or instruction vocabulary than this run's."""
    from srwm.model.pretrained import load_policy

    lp = load_policy(cfg.init_from)
    where = lp.info["path"]
    if lp.variant != cfg.variant:
        raise ValueError(f"init_from {where}: a {lp.variant!r} checkpoint, this run trains {cfg.variant!r}")
    if lp.config != model_cfg:
        raise ValueError(f"init_from {where}: its model config differs from the {cfg.model!r} preset this run trains")
    if tuple(lp.vocabulary.words) != tuple(vocabulary.words):
        raise ValueError(f"init_from {where}: its instruction vocabulary differs from this run's data")
    model.load_state_dict(lp.model.state_dict())
    return lp.norm_stats, {"path": where, "step": lp.info.get("step"), "checkpoint_sha256": lp.info["checkpoint_sha256"]}


def train(cfg: TrainConfig, run_dir: str | Path, resume: bool = False, log=print) -> TrainResult:
    """Train ``cfg`` into ``run_dir`` (``--resume``: exactly where its last checkpoint stopped)."""
    return Trainer(cfg, run_dir, resume, log).run()


def _val_line(v: dict) -> str:
    f = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    return (f"val step {v['step']}: rank_acc {f(v.get('rank_acc'))} (kinematic {f(v.get('kinematic_rank_acc'))}) "
            f"shuffle_gap {f(v.get('shuffle_gap'))} "
            f"binding {f(v.get('binding_acc'))} role_err {f(v.get('role_error'))} "
            f"rel_auroc {f(v.get('relation_auroc'))} phase_f1 {f(v.get('phase_macro_f1'))} "
            f"fm_err {f(v.get('fm_action_error'))} pairs {v.get('n_pairs')} "
            f"{'eligible' if v.get('eligible') else 'NOT eligible: ' + '; '.join(v.get('reasons', []))}")


def _prune(run_dir: Path, keep_last: int, accept: Acceptance, keep_every: int = 0) -> None:
    """Delete old checkpoints beyond the last ``keep_last``, never the selected one, ``last``, or the first
    checkpoint at or past each multiple of ``keep_every`` (validations fall every epoch, whose length need not
    divide it: a 619-step epoch never lands on a multiple of 2,000)."""
    if keep_last <= 0:
        return
    root = run_dir / ck.CHECKPOINTS
    steps = sorted(int(p.name) for p in root.iterdir() if p.is_dir() and not p.is_symlink() and p.name.isdigit())
    sel = accept.selected()
    keep = set(steps[-keep_last:]) | ({sel.step} if sel else set())
    if keep_every > 0:
        keep |= {s for p, s in zip([0] + steps, steps) if s // keep_every > p // keep_every}
    import shutil

    for s in steps:
        if s not in keep:
            shutil.rmtree(ck.step_dir(run_dir, s), ignore_errors=True)
