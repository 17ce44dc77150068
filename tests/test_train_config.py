"""Train configs: every registered run file loads; bad fields are named; Table 4 switches map to weights."""

from pathlib import Path

import pytest

from srwm.train.config import TrainConfig, load_train_config

RUNS = sorted((Path(__file__).resolve().parents[1] / "data_manifests" / "train").glob("*.toml"))


@pytest.mark.parametrize("path", RUNS, ids=lambda p: p.stem)
def test_registered_run_files_load(path):
    cfg = load_train_config(path)
    assert cfg.data and cfg.acceptance.min_shuffle_gap is not None and len(cfg.acceptance.sha256()) == 64


def test_bad_train_configs_name_the_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('variant = "srwm"\nbatch_sise = 4\n')
    with pytest.raises(ValueError, match=r"bad.toml.*batch_sise"):
        load_train_config(bad)
    with pytest.raises(ValueError, match="unknown variant"):
        TrainConfig(variant="nope")
    with pytest.raises(ValueError, match="loss weight"):
        TrainConfig(loss_weights={"nope": 1.0})
    w = TrainConfig(table4="no_preservation", counterfactual=False).weights()
    assert w.preserve == 0 and w.counterfactual == 0 and w.phase == 1
