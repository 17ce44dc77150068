"""`srwm-eval select`: eligible checkpoints ranked by closed-loop success on sampled validation placements."""

import json

import pytest
import torch

from srwm.eval.protocol import RunConfigError, load_run_config

pytestmark = pytest.mark.sim
torch.set_num_threads(1)

SELECT = """
name = "select_test"
suite = "libero_spatial"
tasks = [0]
placement = "{placement}"
placement_seeds = [3]
placement_split = "{split}"
seeds = [0]

[[checkpoints]]
name = "srwm"
path = "{run}"

[decision]
K = 1
rules = ["candidate0"]
prefix_steps = 8

[protocol]
step_limit = 8
render_size = 64
"""


@pytest.fixture(scope="module")
def train_run(train_smoke, tmp_path_factory):
    from srwm.train.config import AcceptanceConfig

    # smoke has no val episode: validation reads train windows; every checkpoint is eligible
    return train_smoke(tmp_path_factory.mktemp("select") / "train", max_steps=4, val_every_steps=2, val_split="train",
                       keep_last=1, keep_every=2,
                       acceptance=AcceptanceConfig(min_shuffle_gap=-1.0, min_rank_acc=0.0, floor={}, max_relative_drop=1.0))


def test_select_ranks_every_kept_eligible_checkpoint_by_validation_success(train_run, tmp_path, capsys):
    from srwm.cli.eval import main
    from srwm.model.pretrained import load_policy

    kept = sorted(p.name for p in (train_run / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == ["000002", "000004"]  # keep_every kept step 2 although keep_last is 1
    (tmp_path / "sel.toml").write_text(SELECT.format(placement="sampled", split="val", run=train_run))
    assert main(["select", str(tmp_path / "sel.toml"), "--out", str(tmp_path / "out")]) == 0
    sel = json.loads((train_run / "selection.json").read_text())
    printed = capsys.readouterr().out  # one success line per checkpoint, each named by its weights' hash
    assert sorted(line.split()[0] for line in printed.splitlines() if line.startswith("srwm@")) == sorted(
        f"srwm@{c['checkpoint_sha256'][:8]}" for c in sel["candidates"].values())
    assert "Oracle@1" not in printed
    assert sel["selected_by"] == "closed_loop_validation" and sel["split"] == "val"
    assert set(sel["candidates"]) == {"2", "4"} and sel["step"] in (2, 4)
    assert sel["value"] == max(c["success"] for c in sel["candidates"].values())
    v = sel["validation"]
    assert v["placement_seeds"] == [3] and len(v["rollout_keys"]) == 2
    assert all((tmp_path / "out" / "rollouts" / f"{k}.rollouts.parquet").exists() for k in v["rollout_keys"])
    assert load_policy(train_run).info["step"] == sel["step"]  # what a run config's path now loads


def test_select_min_step_leaves_earlier_checkpoints_out(train_run, tmp_path):
    from srwm.eval.select import select

    text = SELECT.format(placement="sampled", split="val", run=train_run)
    (tmp_path / "sel.toml").write_text(text.replace('path = "', 'min_step = 3\npath = "'))
    with pytest.raises(RunConfigError, match=r"\['lewm'\] are not registered"):
        select(load_run_config(tmp_path / "sel.toml"), tmp_path / "out", checkpoints=("lewm",))
    sel = select(load_run_config(tmp_path / "sel.toml"), tmp_path / "out", checkpoints=("srwm",))["srwm"]
    assert set(sel["candidates"]) == {"4"} and sel["step"] == 4 and sel["min_step"] == 3
    assert [k.split("__")[0] for k in sel["validation"]["rollout_keys"]] == ["srwm@000004"]
    (tmp_path / "late.toml").write_text(text.replace('path = "', 'min_step = 5\npath = "'))
    with pytest.raises(RunConfigError, match="no eligible checkpoint at step >= 5"):
        select(load_run_config(tmp_path / "late.toml"), tmp_path / "out2")


@pytest.mark.parametrize("placement,split", [("official", "test"), ("sampled", "train")])
def test_select_refuses_anything_but_validation_placements(train_run, tmp_path, placement, split):
    from srwm.eval.select import select

    text = SELECT.format(placement=placement, split=split, run=train_run)
    if placement == "official":
        text = text.replace("placement_seeds = [3]", "test_inits = [0]").replace('placement_split = "test"\n', "")
    (tmp_path / "sel.toml").write_text(text)
    with pytest.raises(RunConfigError, match="validation placements"):
        select(load_run_config(tmp_path / "sel.toml"), tmp_path / "out")


def test_learning_curve_reads_the_closed_loop_selection(train_run, tmp_path):
    import importlib.util
    import shutil
    from pathlib import Path

    from srwm.eval.select import select

    path = Path(__file__).resolve().parents[1] / "scripts" / "learning_curve.py"
    spec = importlib.util.spec_from_file_location("learning_curve", path)
    lc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lc)
    run = tmp_path / "train"
    shutil.copytree(train_run, run)
    (run / "selection.json").write_text(json.dumps({"step": 4, "selected_by": "rank_acc"}))
    with pytest.raises(SystemExit, match="closed-loop validation"):  # an acceptance-only selection is refused
        lc.read_run(run)
    (tmp_path / "sel.toml").write_text(SELECT.format(placement="sampled", split="val", run=run))
    select(load_run_config(tmp_path / "sel.toml"), tmp_path / "out")
    rows = lc.read_run(run)
    assert [r["step"] for r in rows] == [2, 4] and all(r["demos_per_task"] == 1 for r in rows)  # smoke: 1 demo
    assert lc.main([str(run), "--out", str(tmp_path / "curve")]) == 0
    assert (tmp_path / "curve.png").stat().st_size > 0 and "step 4" in (tmp_path / "curve.md").read_text()
