"""Training and closed loop see the same inputs, and a dataset's own actions succeed through the evaluator.

The evaluator is started from the smoke episode's own sampled placement; its first `ModelInputs`
must be the training window anchored at that episode's frame 0 (images within codec error,
everything else exact), and the checkpoint's first chunk the one it gives on that window. The
`replay:` generator executes the stored actions through `srwm-eval`'s whole path and succeeds
where the build's expert did.
"""

import json

import numpy as np
import pytest
import torch

from srwm.eval.rules import Rule

pytestmark = pytest.mark.sim
torch.set_num_threads(1)

CAMS = ["agentview", "robot0_eye_in_hand"]


@pytest.fixture(scope="module")
def episode0(smoke_dataset):
    rec = json.loads((smoke_dataset / "meta" / "srwm_episodes.jsonl").read_text().splitlines()[0])
    assert rec["pool"] == "expert" and rec["placement"] == "sampled" and rec["success"]
    return rec


@pytest.fixture(scope="module")
def checkpoint(train_smoke, tmp_path_factory):
    return train_smoke(tmp_path_factory.mktemp("inputs_ckpt") / "train", max_steps=3)


@pytest.fixture(scope="module")
def task_env():
    from srwm.eval.rollout import TaskEnv

    te = TaskEnv.make("libero_spatial", 0, 64, CAMS)
    yield te
    te.close()


def _window_at(smoke_dataset, gen, tmp_path, frame: int):
    from srwm.datasets.windows import TrainingWindows, WindowConfig, collate_windows

    w = TrainingWindows(smoke_dataset, WindowConfig.from_model_config(gen.config, cache_dir=str(tmp_path),
                                                                      progress=False), vocabulary=gen.vocabulary)
    a = w.parts[0].anchors
    (j,) = np.flatnonzero((a["episode"] == 0) & (a["frame"] == frame))
    return collate_windows([w[int(j)]]).inputs


def _first_replan(te, gen, episode0):
    """The evaluator's first ModelInputs and the chunk its model generated from them."""
    from srwm.eval.rollout import RolloutSettings, run_rollout

    seen, chunks = [], []
    generate = gen.model.generate

    def spy(*a, **k):
        out = generate(*a, **k)
        chunks.append(out)
        return out

    gen.model.generate = spy
    try:
        st = RolloutSettings(K=1, prefix_steps=8, step_limit=8)
        res = run_rollout(te, gen, Rule("candidate0", 0), None, episode0["placement_seed"], 0, st,
                          input_hook=seen.append, placement_seed=episode0["placement_seed"])
    finally:
        gen.model.generate = generate
    return seen[0], chunks[0], res


def test_the_evaluators_first_inputs_are_the_training_window_at_frame_0(smoke_dataset, checkpoint, task_env,
                                                                          episode0, tmp_path):
    from srwm.eval.policy import load_generator

    gen = load_generator(str(checkpoint))
    ev, _, _ = _first_replan(task_env, gen, episode0)
    tr = _window_at(smoke_dataset, gen, tmp_path, 0)
    assert ev.images.shape == tr.images.shape and ev.images.dtype == tr.images.dtype == torch.uint8
    err = (ev.images.int() - tr.images.int()).abs().float()
    assert err.mean() < 3.0 and torch.quantile(err.flatten(), 0.99) < 25, (err.mean(), err.max())  # codec error
    # the history before frame 0: frame 0 again, no-op past actions, on both sides
    assert torch.equal(ev.images[:, 0], ev.images[:, -1]) and torch.equal(tr.images[:, 0], tr.images[:, -1])
    for name in ("state", "instruction_ids", "instruction_mask", "past_actions", "leaf_mask"):
        a, b = getattr(ev, name), getattr(tr, name)
        assert a.shape == b.shape and torch.equal(a.to(b.dtype), b), name
    assert (ev.past_actions[..., -1] == -1).all() and (ev.past_actions[..., :6] == 0).all()


def test_the_evaluators_first_chunk_is_the_checkpoints_chunk_on_that_window(smoke_dataset, checkpoint, task_env,
                                                                             episode0, tmp_path):
    from srwm.eval.policy import load_generator

    gen = load_generator(str(checkpoint))
    _, ev_chunk, res = _first_replan(task_env, gen, episode0)
    seeds = torch.tensor([[res.seeds_first[0]]], dtype=torch.long)
    with torch.no_grad():
        chunks = {f: gen.model.generate(gen.model.encode(_window_at(smoke_dataset, gen, tmp_path / str(f), f)), 1,
                                        None, seeds) for f in (0, 8)}
    same = (ev_chunk - chunks[0]).abs().max().item()
    other = (chunks[8] - chunks[0]).abs().max().item()  # another frame's window: what a mismatch looks like
    assert same < 0.05 and same < other / 5, (same, other)
    # what was executed: that chunk's prefix through the safety layer's bounds
    want = np.clip(ev_chunk[0, 0, :8].numpy(), res.safety.low, res.safety.high)
    np.testing.assert_allclose(res.actions[:8], want, atol=1e-6)


def test_replay_of_the_smoke_episode_succeeds_through_srwm_eval(smoke_dataset, episode0, tmp_path):
    from srwm.records import outcomes as R
    from srwm.eval.parallel import evaluate
    from srwm.eval.protocol import load_run_config

    (tmp_path / "run.toml").write_text(f'''
name = "replay_smoke"
suite = "libero_spatial"
tasks = [0]
placement = "sampled"
placement_seeds = [{episode0["placement_seed"]}]
placement_split = "train"
seeds = [0]

[[checkpoints]]
name = "replay"
path = "replay:{smoke_dataset}"

[decision]
K = 1
rules = ["candidate0"]
prefix_steps = 8
''')
    cfg = load_run_config(tmp_path / "run.toml")
    out = evaluate(cfg, tmp_path / "out")
    assert out["rows"] == 1
    (row,) = R.read_rollouts(sorted((tmp_path / "out" / "rollouts").glob("*.parquet")))
    assert row.success and row.variant == "replay" and row.steps < cfg.step_limit
    # the executed actions are the stored ones, step for step, until LIBERO counted the success
    from srwm.eval.replay import read_episodes

    ep = read_episodes(smoke_dataset)[("libero_spatial", 0, episode0["placement_seed"])]
    with np.load(next((tmp_path / "out" / "logs").glob("*.npz"))) as z:
        acts = z["actions"]
    np.testing.assert_allclose(acts, ep.actions[:len(acts)], atol=1e-6)
