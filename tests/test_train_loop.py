"""srwm-train on the real smoke dataset: training reduces the loss; SIGINT writes a resumable
checkpoint and the resumed run continues with exactly the losses of the uninterrupted run;
logs, curves, validation records and the CLI."""

import json
import os
import threading
import time

import pytest
import torch

from srwm.datasets.windows import TrainingWindows, WindowConfig, collate_windows
from srwm.model.config import get_config
from srwm.model.factory import build_model
from srwm.model.losses import srwm_objective
from srwm.model.pretrained import load_policy
from srwm.train.config import TrainConfig
from srwm.train.logs import RunLog
from srwm.train.loop import train
from srwm.train.validate import apply_action_mask, batch_inputs

pytestmark = pytest.mark.sim
torch.set_num_threads(1)

STEPS = 10


def _cfg(data, **kw):
    base = dict(data=[str(data)], batch_size=4, lr=1e-3, warmup_steps=2, max_steps=STEPS, log_every=1,
                val_split="train", val_max_windows=8, epoch_len=400, seed=3)
    return TrainConfig(**{**base, **kw})


def _fixed_objective(model, batch):
    """The objective of one fixed batch under a fixed seed (same FM noise / repair rows)."""
    model.eval()
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(0)
        out = apply_action_mask(model(batch_inputs(batch)), batch.labels)
        total, _ = srwm_objective(out, batch.labels, role_names=getattr(model, "role_names", None))
    return float(total)


def _losses(run):
    return [(r["step"], r["total"], r["act"], r["group.sem"]) for r in RunLog.rows(run / "logs" / "train.jsonl")]


@pytest.fixture(scope="module")
def uninterrupted(smoke_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("train") / "a"
    res = train(_cfg(smoke_dataset), run, log=lambda *a: None)
    return run, res


def test_training_reduces_the_loss_and_writes_logs_curves_records(smoke_dataset, uninterrupted):
    run, res = uninterrupted
    assert res.status == "finished" and res.step == STEPS
    cfg = get_config("cpu")
    ds = TrainingWindows([smoke_dataset], WindowConfig.from_model_config(cfg, progress=False), "train")
    batch = collate_windows([ds[i] for i in range(0, len(ds), max(len(ds) // 8, 1))][:8])
    torch.manual_seed(3)
    init = build_model(cfg, "srwm")
    init.set_norm_stats(ds.norm_stats)
    trained = load_policy(run / "checkpoints" / f"{STEPS:06d}").model
    assert _fixed_objective(trained, batch) < _fixed_objective(init, batch)
    rows = RunLog.rows(run / "logs" / "train.jsonl")
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    assert {"lewm", "role", "dyn", "contact", "predicate", "preserve", "phase", "fixture", "act", "shuf", "suffix"} <= set(rows[0])
    assert (run / "logs" / "train.csv").read_text().splitlines()[0].startswith("step,epoch,lr,total")
    assert "rank_acc" in (run / "logs" / "val.csv").read_text().splitlines()[0]
    val = RunLog.rows(run / "logs" / "val.jsonl")[-1]  # per negative type: the model and the kinematic shortcut
    assert val["n_pairs"] > 0 and val["rank_acc_by_type"]
    assert set(val["rank_acc_by_type"]) == set(val["kinematic_rank_acc_by_type"])
    assert all(0.0 <= x <= 1.0 for x in val["kinematic_rank_acc_by_type"].values())
    # the per-type figures near-chance acceptance pools (issue 23): every pair counted once
    assert set(val["shuffle_gap_by_type"]) == set(val["n_pairs_by_type"]) == set(val["rank_acc_by_type"])
    assert sum(val["n_pairs_by_type"].values()) == val["n_pairs"]
    b = RunLog.rows(run / "logs" / "batches.jsonl")[0]
    assert len(b["pool"]) == 4 and set(b["pool"]) <= {"expert", "deviation", "repair"} and "source_episode" in b
    assert (run / "curves.png").stat().st_size > 1000
    from srwm.records.outcomes import read_validation

    val = read_validation(run / "validation.validation.parquet")
    assert val[-1].step == STEPS and val[-1].split == "train" and val[-1].n_windows == 8
    assert val[-1].relation_auroc is None or 0 <= val[-1].relation_auroc <= 1
    sel = json.loads((run / "selection.json").read_text())
    assert sel["split"] == "train" and sel["acceptance"]["min_shuffle_gap"] == 0.0


def test_sigint_checkpoint_and_exact_resume(smoke_dataset, uninterrupted, tmp_path):
    ref = _losses(uninterrupted[0])
    run = tmp_path / "b"
    log = run / "logs" / "train.jsonl"

    def interrupt():  # SIGINT once two steps are logged, wherever the run then is
        while not (log.exists() and len(log.read_text().splitlines()) >= 2):
            time.sleep(0.05)
        os.kill(os.getpid(), 2)

    t = threading.Thread(target=interrupt, daemon=True)
    t.start()
    first = train(_cfg(smoke_dataset), run, log=lambda *a: None)
    t.join()
    assert first.status == "interrupted" and 2 <= first.step < STEPS
    assert (run / "checkpoints" / "last").resolve().name == f"{first.step:06d}"
    second = train(_cfg(smoke_dataset), run, resume=True, log=lambda *a: None)
    assert second.status == "finished" and second.step == STEPS
    got = _losses(run)
    assert [s for s, *_ in got] == list(range(1, STEPS + 1))
    for (s, *a), (_, *b) in zip(got, ref):
        assert a == pytest.approx(b, rel=1e-5, abs=1e-6), f"step {s}: resumed {a} vs uninterrupted {b}"
    with pytest.raises(ValueError, match="different train config"):
        train(_cfg(smoke_dataset, lr=5e-4), run, resume=True, log=lambda *a: None)


def test_cli_errors_and_table4_variant(smoke_dataset, tmp_path, capsys):
    from srwm.cli.train import main

    assert main(["--config", "cpu", "--variant", "nope", "--data", str(smoke_dataset), "--out", str(tmp_path / "x")]) == 1
    assert "nope" in capsys.readouterr().err
    assert main(["--variant", "srwm", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "y")]) == 1
    assert "missing" in capsys.readouterr().err
    toml = tmp_path / "run.toml"
    toml.write_text(f'data = ["{smoke_dataset}"]\nbatch_size = 2\nval_split = "train"\nval_max_windows = 4\n'
                    'epoch_len = 400\n[acceptance]\nmin_shuffle_gap = 0.05\n')
    assert main(["--train-config", str(toml), "--variant", "no_phase", "--max-steps", "2", "--out", str(tmp_path / "z")]) == 0
    out = capsys.readouterr().out
    assert "finished at step 2" in out and "curves:" in out
    saved = json.loads((tmp_path / "z" / "train_config.json").read_text())["config"]
    assert saved["table4"] == "no_phase" and saved["acceptance"]["min_shuffle_gap"] == 0.05


def test_a_non_finite_loss_stops_naming_step_and_term(smoke_dataset, tmp_path):
    from srwm.train.loop import NonFiniteLoss

    with pytest.raises(NonFiniteLoss, match=r"step \d+: non-finite loss term\(s\) \[.+\]"):
        train(_cfg(smoke_dataset, lr=1e30, warmup_steps=0, max_steps=6, grad_clip=0.0), tmp_path / "nan", log=lambda *a: None)
    assert (tmp_path / "nan" / "checkpoints" / "last").exists()  # the state before it is kept for diagnosis


def test_blind_images_trains_on_zeroed_images_and_is_refused_closed_loop(smoke_dataset, tmp_path, monkeypatch):
    """The blind shortcut baseline (issue 23): every image the model sees in training and validation is
    zero; its checkpoint says so and the evaluator refuses it as a policy."""
    from srwm.eval.policy import load_generator
    from srwm.model.world_model import WorldModel

    seen = []
    forward = WorldModel.forward

    def spy(self, inputs, *a, **k):
        seen.append((float(inputs.images.float().abs().max()), inputs.future_images is None
                     or float(inputs.future_images.float().abs().max())))
        return forward(self, inputs, *a, **k)

    monkeypatch.setattr(WorldModel, "forward", spy)
    cfg = _cfg(smoke_dataset, blind_images=True, max_steps=3)
    assert cfg.to_dict()["blind_images"] and "blind_images" not in _cfg(smoke_dataset).to_dict()
    train(cfg, tmp_path / "blind", log=lambda *a: None)
    assert len(seen) >= 3 and all(m == 0.0 and f in (True, 0.0) for m, f in seen), seen[:4]
    lp = load_policy(tmp_path / "blind")
    assert lp.info["blind_images"]
    with pytest.raises(ValueError, match="blind_images"):
        load_generator(str(tmp_path / "blind"))
