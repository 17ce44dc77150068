"""Checkpoints (contract 3): safetensors + JSON only, LeRobot layout, exact optimiser/RNG state,
and a checkpoint written by one process loads and predicts identically in another."""

import json
import subprocess
import sys

import torch

from srwm.model.config import cpu_config
from srwm.model.factory import build_model
from srwm.inputs import random_inputs
from srwm.inputs import InstructionVocabulary
from srwm.confio import sha256_file
from srwm.model.pretrained import load_policy
from srwm.records import checkpoint as ck

torch.set_num_threads(1)

STATS = {"action": {"mean": [0.1] * 7, "std": [0.5] * 7, "min": [-1.0] * 7, "max": [1.0] * 7},
         "observation.state": {"mean": [0.2] * 8, "std": [2.0] * 8, "min": [-3.0] * 8, "max": [3.0] * 8}}
VOCAB = InstructionVocabulary.from_instructions(["put the bowl on the plate", "open the drawer"])

PREDICT = """
import sys, torch
torch.set_num_threads(1)
from srwm.confio import sha256_file
from srwm.model.pretrained import load_policy
from srwm.inputs import random_inputs
pol = load_policy(sys.argv[1])
inp = random_inputs(pol.config, 2, seed=4, training=False)
out = pol.model.replan(inp, 3, seeds=torch.tensor([[1, 2, 3], [4, 5, 6]]))
torch.save({"chunk": out["chunk"], "scores": out["selection"].scores}, sys.argv[2])
print(pol.variant, pol.info["checkpoint_sha256"], pol.info["selection"]["how"])
"""


def _trained_model():
    torch.manual_seed(0)
    model = build_model(cpu_config(), "srwm")
    model.set_norm_stats(STATS)
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (s + 1))
    from srwm.model.losses import srwm_objective

    total, _ = srwm_objective(model(random_inputs(model.config, 2)), {}, role_names=model.role_names)
    total.backward()
    opt.step()
    sched.step()
    return model, opt, sched


def test_checkpoint_layout_no_pickles_and_exact_training_state(tmp_path):
    model, opt, sched = _trained_model()
    d = ck.save_checkpoint(tmp_path, 7, model, "srwm", VOCAB, STATS, {"data_manifest_hashes": {"smoke": {"manifest_hash": "ab"}}},
                           opt, sched, {"epoch": 1, "position": 16}, {"epoch": 1})
    assert d == tmp_path / "checkpoints" / "000007"
    assert (tmp_path / "checkpoints" / "last").is_symlink() and (tmp_path / "checkpoints" / "last").resolve() == d
    files = sorted(p.name for p in d.rglob("*") if p.is_file())
    assert all(f.endswith((".json", ".safetensors")) for f in files), files
    for p in d.rglob("*"):  # nothing pickled anywhere
        if p.is_file():
            assert not p.read_bytes().startswith(b"\x80"), p
    cfg = json.loads((d / "pretrained_model" / "config.json").read_text())
    assert cfg["variant"] == "srwm" and cfg["vocabulary"] == list(VOCAB.words) and cfg["norm_stats"] == STATS
    assert cfg["model_config"]["time_base"]["chunk"] == 16 and cfg["data_manifest_hashes"]["smoke"]["manifest_hash"] == "ab"
    # optimiser / scheduler / RNG come back exactly
    model2, opt2, sched2 = _trained_model()
    for p in model2.parameters():
        p.data.add_(1.0)
    torch.manual_seed(123)
    opt_ref = {k: {n: v.clone() if torch.is_tensor(v) else v for n, v in s.items()} for k, s in opt.state_dict()["state"].items()}
    st = ck.load_training_state(d, opt2, sched2)
    assert st["sampler"] == {"epoch": 1, "position": 16} and st["training"]["step"] == 7
    for k, s in opt2.state_dict()["state"].items():
        for n, v in s.items():
            assert torch.equal(torch.as_tensor(v), torch.as_tensor(opt_ref[k][n])), (k, n)
    assert opt2.state_dict()["param_groups"] == opt.state_dict()["param_groups"]
    assert sched2.last_epoch == sched.last_epoch and sched2.get_last_lr() == sched.get_last_lr()
    # the RNG was restored to the state at save time, not the reseeded one
    ck.load_training_state(d)
    a = torch.rand(3)
    ck.load_training_state(d)
    torch.testing.assert_close(torch.rand(3), a)


def test_a_checkpoint_loads_and_predicts_identically_in_a_fresh_process(tmp_path):
    model, opt, sched = _trained_model()
    ck.save_checkpoint(tmp_path / "run", 3, model, "srwm", VOCAB, STATS, {}, opt, sched)
    pol = load_policy(tmp_path / "run")  # run dir without a selection: the last checkpoint
    assert pol.info["selection"]["how"] == "last" and pol.norm_stats == STATS
    torch.testing.assert_close(pol.model.action_std, torch.full((7,), 0.5))
    model.eval()
    inp = random_inputs(model.config, 2, seed=4, training=False)
    seeds = torch.tensor([[1, 2, 3], [4, 5, 6]])
    ref = model.replan(inp, 3, seeds=seeds)
    out_file = tmp_path / "pred.pt"
    r = subprocess.run([sys.executable, "-c", PREDICT, str(tmp_path / "run" / "checkpoints" / "000003" / "pretrained_model"),
                        str(out_file)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    variant, sha, how = r.stdout.split()
    assert variant == "srwm" and how == "given" and sha == sha256_file(
        tmp_path / "run" / "checkpoints" / "000003" / "pretrained_model" / "model.safetensors")
    got = torch.load(out_file)
    assert torch.equal(got["chunk"], ref["chunk"]) and torch.equal(got["scores"], ref["selection"].scores)


def test_load_policy_errors_name_the_file(tmp_path):
    import pytest

    with pytest.raises(ck.CheckpointError, match=str(tmp_path)):
        load_policy(tmp_path)
    model, _, _ = _trained_model()
    pm = tmp_path / "pm"
    ck.save_pretrained(pm, model, "srwm", VOCAB, STATS)
    cfg = json.loads((pm / "config.json").read_text())
    cfg["variant"] = "lewm_fm"
    (pm / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ck.CheckpointError, match="model.safetensors"):
        load_policy(pm)


SAVE = """
import sys, torch
from srwm.inputs import InstructionVocabulary
from srwm.model.config import cpu_config
from srwm.model.factory import build_model
from srwm.records import checkpoint as ck
torch.manual_seed(0)
ck.save_pretrained(__import__("pathlib").Path(sys.argv[1]), build_model(cpu_config(), "srwm"), "srwm",
                   InstructionVocabulary.from_instructions(["open the drawer"]), {})
"""


def test_the_same_weights_give_the_same_file_in_every_process(tmp_path):
    # safetensors writes its metadata map in a per-process hash order: two keys made a checkpoint's
    # bytes (and sha256, the records' identity of a checkpoint) differ between runs
    shas = []
    for i in range(4):
        r = subprocess.run([sys.executable, "-c", SAVE, str(tmp_path / f"p{i}")], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        shas.append(sha256_file(tmp_path / f"p{i}" / "model.safetensors"))
    assert len(set(shas)) == 1
