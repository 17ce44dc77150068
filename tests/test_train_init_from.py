"""`init_from` (issue 22, data-aggregation rounds): a run starts from a trained checkpoint's weights and
normalisation instead of a random init, says which one in its checkpoints' config.json, and refuses a
checkpoint of another variant. The cpu SR-WM on the smoke build (real LeRobot dataset, a few steps)."""

import json
from pathlib import Path

import pytest
import torch


def _params(path):
    from srwm.model.pretrained import load_policy

    lp = load_policy(path)
    return lp, {k: v.detach().clone() for k, v in lp.model.named_parameters()}


@pytest.mark.sim
def test_a_round_starts_from_the_previous_rounds_weights_and_normalisation(train_smoke, tmp_path):
    from srwm.confio import sha256_file
    from srwm.records import checkpoint as ck
    from srwm.train.config import TrainConfig
    from srwm.train.loop import train

    a = train_smoke(tmp_path / "a", max_steps=2)
    prev, want = _params(a)
    # the previous round's normalisation made unlike the one this data gives (its action std doubled, in the
    # weights' buffers and in config.json alike), so that the run's own stats cannot pass for it
    stats = json.loads(json.dumps(prev.norm_stats))
    stats["action"]["std"] = [2.0 * x for x in stats["action"]["std"]]
    prev.model.set_norm_stats(stats)
    init = tmp_path / "prev" / "pretrained_model"
    ck.save_pretrained(init, prev.model, prev.variant, prev.vocabulary, stats, {"step": 2})
    # lr 0: one step leaves every parameter where the previous round's checkpoint had it
    b = train_smoke(tmp_path / "b", max_steps=1, lr=0.0, init_from=str(init))
    lp, got = _params(b)
    assert got.keys() == want.keys()
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=0, msg=k)
    assert lp.norm_stats == stats != prev.norm_stats
    torch.testing.assert_close(lp.model.action_std, prev.model.action_std, rtol=0, atol=0)  # the doubled buffers
    meta = json.loads((Path(lp.info["path"]) / "config.json").read_text())
    assert meta["init_from"]["checkpoint_sha256"] == sha256_file(init / ck.WEIGHTS_NAME)
    assert meta["train_config"]["init_from"] == str(init) and meta["init_from"]["step"] == 2

    with pytest.raises(ValueError, match=r"init_from .*: a 'srwm' checkpoint, this run trains 'lewm_fm'"):
        train(TrainConfig(data=list(meta["train_config"]["data"]), variant="lewm_fm", init_from=str(a), max_steps=1,
                          batch_size=2, device="cpu", precision="fp32", sigreg_projections=32),
              tmp_path / "c", log=lambda *x: None)


def test_from_scratch_configs_hash_as_before_the_option():
    from srwm.train.config import TrainConfig

    assert "init_from" not in TrainConfig().to_dict()
    assert TrainConfig(init_from="checkpoints/x").to_dict()["init_from"] == "checkpoints/x"
