"""Checkpoints in LeRobot's layout, safetensors + JSON only (contract 3).

    RUN/checkpoints/<step:06d>/pretrained_model/{config.json, model.safetensors}
    RUN/checkpoints/<step:06d>/training_state/{optimizer_state.safetensors, optimizer_param_groups.json,
                                              scheduler_state.json, rng_state.safetensors, rng_state.json,
                                              sampler_state.json, training_step.json}
    RUN/checkpoints/last -> <step:06d>
    RUN/selection.json   the accepted/selected checkpoint (written by acceptance)

``config.json`` holds the model config, variant, instruction vocabulary words,
normalisation stats and dataset manifest hashes. Nothing is pickled: the optimiser
state dict is flattened into named tensors plus a JSON skeleton (``torch.save``
of it would be a pickle). A checkpoint directory is written under a temporary
name and renamed, so a half-written checkpoint never looks like one.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from srwm.inputs import InstructionVocabulary

CHECKPOINTS = "checkpoints"
PRETRAINED = "pretrained_model"
TRAINING_STATE = "training_state"
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
SELECTION_NAME = "selection.json"
FORMAT = "srwm-checkpoint-1"


class CheckpointError(ValueError):
    pass


def step_dir(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / CHECKPOINTS / f"{step:06d}"


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


# ------------------------------------------------------------------------------------ optimiser state
def flatten_optimizer_state(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """torch optimiser state_dict -> (named tensors, JSON skeleton). Inverse: ``unflatten_optimizer_state``."""
    tensors: dict[str, torch.Tensor] = {}
    skeleton: dict = {"param_groups": state["param_groups"], "state": {}}
    for pid, st in state["state"].items():
        entry = {}
        for name, v in st.items():
            if torch.is_tensor(v):
                key = f"state.{pid}.{name}"
                tensors[key] = v.detach().cpu().contiguous()
                entry[name] = {"tensor": key}
            else:
                entry[name] = {"value": v}
        skeleton["state"][str(pid)] = entry
    return tensors, skeleton


def unflatten_optimizer_state(tensors: dict[str, torch.Tensor], skeleton: dict) -> dict:
    state = {}
    for pid, entry in skeleton["state"].items():
        state[int(pid)] = {
            name: (tensors[spec["tensor"]] if "tensor" in spec else spec["value"]) for name, spec in entry.items()
        }
    groups = [dict(g, betas=tuple(g["betas"])) if "betas" in g else dict(g) for g in skeleton["param_groups"]]
    return {"state": state, "param_groups": groups}


# ------------------------------------------------------------------------------------ RNG state
def rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    np_state = np.random.get_state()
    py = random.getstate()
    meta = {
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [py[0], list(py[1]), py[2]],
    }
    return tensors, meta


def set_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("torch_cuda_"))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    n = meta["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = meta["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


# ------------------------------------------------------------------------------------ save
def save_pretrained(out_dir: Path, model, variant: str, vocabulary: InstructionVocabulary,
                    norm_stats: dict, extra: dict | None = None) -> None:
    """``config.json`` + ``model.safetensors`` of ``model`` (a ``model.world_model.WorldModel``; float32
    tensors, buffers included) into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    vocabulary.check_fits(model.config.instruction)
    sd = {k: v.detach().float().cpu().contiguous() if v.is_floating_point() else v.detach().cpu().contiguous()
          for k, v in model.state_dict().items()}
    # one metadata key: safetensors writes its metadata map in hash order, so two keys made the bytes (and
    # the checkpoint's sha256) differ between processes for the same weights; the format is in config.json
    save_file(sd, str(out_dir / WEIGHTS_NAME), metadata={"format": "pt"})
    cfg = {
        "format": FORMAT,
        "type": "srwm",
        "variant": variant,
        "model_config": model.config.to_dict(),
        "vocabulary": list(vocabulary.words),
        "norm_stats": norm_stats,
        **(extra or {}),
    }
    _write_json(out_dir / CONFIG_NAME, cfg)


def save_checkpoint(run_dir: Path, step: int, model, variant: str, vocabulary: InstructionVocabulary,
                    norm_stats: dict, extra: dict, optimizer=None, scheduler=None, sampler_state: dict | None = None,
                    training: dict | None = None) -> Path:
    """Write checkpoint ``step`` atomically, point ``last`` at it; returns its directory."""
    run_dir = Path(run_dir)
    final = step_dir(run_dir, step)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_pretrained(tmp / PRETRAINED, model, variant, vocabulary, norm_stats, extra)
    ts = tmp / TRAINING_STATE
    ts.mkdir(parents=True)
    if optimizer is not None:
        tensors, skeleton = flatten_optimizer_state(optimizer.state_dict())
        save_file(tensors, str(ts / "optimizer_state.safetensors"))
        _write_json(ts / "optimizer_param_groups.json", skeleton)
    if scheduler is not None:
        _write_json(ts / "scheduler_state.json", {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"})
    rt, rm = rng_state()
    save_file(rt, str(ts / "rng_state.safetensors"))
    _write_json(ts / "rng_state.json", rm)
    _write_json(ts / "sampler_state.json", sampler_state or {})
    _write_json(ts / "training_step.json", {"step": step, **(training or {})})
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    last = run_dir / CHECKPOINTS / "last"
    tmp_link = run_dir / CHECKPOINTS / f".last.tmp-{os.getpid()}"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(final.name)
    os.replace(tmp_link, last)
    return final


def load_training_state(ckpt_dir: Path, optimizer=None, scheduler=None) -> dict:
    """Restore optimiser, scheduler and RNG states of ``ckpt_dir``; returns {sampler, training}."""
    ts = Path(ckpt_dir) / TRAINING_STATE
    if not ts.is_dir():
        raise CheckpointError(f"{ckpt_dir}: no {TRAINING_STATE}/ (not a resumable checkpoint)")
    if optimizer is not None:
        tensors = load_file(str(ts / "optimizer_state.safetensors"))
        skeleton = json.loads((ts / "optimizer_param_groups.json").read_text())
        state = unflatten_optimizer_state(tensors, skeleton)
        dev = next((p.device for g in optimizer.param_groups for p in g["params"]), torch.device("cpu"))
        state["state"] = {k: {n: (v.to(dev) if torch.is_tensor(v) and v.dim() > 0 else v) for n, v in s.items()}
                          for k, s in state["state"].items()}
        optimizer.load_state_dict(state)
    if scheduler is not None:
        sched = json.loads((ts / "scheduler_state.json").read_text())
        if "base_lrs" in sched:
            sched.setdefault("lr_lambdas", [None] * len(sched["base_lrs"]))  # LambdaLR pops it
        scheduler.load_state_dict(sched)
    set_rng_state(load_file(str(ts / "rng_state.safetensors")), json.loads((ts / "rng_state.json").read_text()))
    return {
        "sampler": json.loads((ts / "sampler_state.json").read_text()),
        "training": json.loads((ts / "training_step.json").read_text()),
    }


# ------------------------------------------------------------------------------------ load
def resolve_pretrained(path: str | Path) -> tuple[Path, dict]:
    """A run dir (its selected checkpoint, else ``last``), a checkpoint step dir, or a
    ``pretrained_model`` dir -> (pretrained_model dir, selection info)."""
    path = Path(path)
    if (path / CONFIG_NAME).is_file() and (path / WEIGHTS_NAME).is_file():
        return path, {"how": "given"}
    if (path / PRETRAINED).is_dir():
        return path / PRETRAINED, {"how": "given"}
    if (path / CHECKPOINTS).is_dir():
        sel = path / SELECTION_NAME
        if sel.is_file():
            info = json.loads(sel.read_text())
            if info.get("step") is not None:
                p = step_dir(path, int(info["step"])) / PRETRAINED
                if not p.is_dir():
                    raise CheckpointError(f"{sel}: selected step {info['step']} has no checkpoint at {p}")
                return p, {"how": "selected", **info}
        last = path / CHECKPOINTS / "last"
        if last.exists():
            return last.resolve() / PRETRAINED, {"how": "last", "split": None,
                                                  "note": "no eligible checkpoint was selected"}
    raise CheckpointError(f"{path}: neither a run dir with checkpoints nor a pretrained_model dir")


def read_pretrained(path: str | Path) -> tuple[Path, dict, dict]:
    """A checkpoint path (as ``resolve_pretrained`` takes) -> (pretrained_model dir, its validated
    ``config.json``, selection info). Building the model from it is ``model.pretrained.load_policy``."""
    pdir, selection = resolve_pretrained(path)
    cfg_path = pdir / CONFIG_NAME
    try:
        meta = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{cfg_path}: not valid JSON ({e})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_path}: format {meta.get('format')!r}, this code reads {FORMAT!r}")
    for key in ("model_config", "variant", "vocabulary", "norm_stats"):
        if key not in meta:
            raise CheckpointError(f"{cfg_path}: missing {key!r}")
    return pdir, meta, selection
