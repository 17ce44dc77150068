"""A real closed-loop evaluation: a cpu checkpoint trained on the smoke dataset, the LIBERO simulator,
every decision rule, calibration on a sampled placement, records, call accounting, Oracle@K, resume,
and what reached the model's inputs."""

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from srwm.records import outcomes as R
from srwm.eval.parallel import MCAP_NAME, RunDirError, calibrate, evaluate
from srwm.eval.protocol import load_calibration, load_run_config
from srwm.eval.rules import Rule, oracle_at_k
from srwm.timebase import TimeBase

pytestmark = pytest.mark.sim
torch.set_num_threads(1)

RUN = """
name = "eval_test"
suite = "libero_spatial"
tasks = [0]
test_inits = [1]
seeds = [0]
calibration = "{cal}"

[[checkpoints]]
name = "srwm"
path = "{ckpt}"

[decision]
K = 2
rules = ["candidate0", "fixed", "best_fixed", "random", "selector", "full_resampling", "suffix_repair"]
prefix_steps = 8

[protocol]
step_limit = 16
render_size = 64

[validation]
placement_seeds = [3]
step_limit = 8
repair_calls = 2
"""


@pytest.fixture(scope="module")
def checkpoint(train_smoke, tmp_path_factory):
    return train_smoke(tmp_path_factory.mktemp("eval_ckpt") / "train")


@pytest.fixture(scope="module")
def envs():
    cache = {}
    yield cache
    for te in cache.values():
        te.close()


def test_closed_loop_records_accounting_oracle_resume(checkpoint, envs, tmp_path):
    cfg_path = tmp_path / "run.toml"
    cfg_path.write_text(RUN.format(cal=tmp_path / "cal.json", ckpt=checkpoint))
    cfg = load_run_config(cfg_path)
    cal_path = calibrate(cfg, tmp_path / "calib", envs=envs)
    cal = load_calibration(cal_path, cfg)
    assert cal.split == "val" and cal.placement == "sampled" and cal.min_distance_to_official > 1e-6
    g = cal.generators["srwm"]
    assert g.max_generation_calls == 4 and 0 <= g.best_fixed_id < 2 and np.isfinite(g.eta)
    # the repair rules' operating point on validation: passing needs both the score and no predicted violation
    assert 0.0 <= g.validation_acceptance <= g.validation_no_violation <= 1.0
    val_rows = R.read_rollouts(sorted((tmp_path / "calib" / "rollouts").glob("*.parquet")))
    assert {(r.split, r.init_kind) for r in val_rows} == {("val", "sampled")}

    out = tmp_path / "run"
    s = evaluate(cfg, out, envs=envs)
    assert s["ran"] == 6 and s["derived"] == 1  # candidate0, fixed 1, random, selector, resampling, repair
    rows = R.read_rollouts(sorted((out / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}")))
    by_rule = {(r.rule, r.candidate_id): r for r in rows}
    assert set(by_rule) == {("candidate0", 0), ("fixed", 1), ("best_fixed", g.best_fixed_id), ("random", None),
                            ("selector", None), ("full_resampling", None), ("suffix_repair", None)}
    for r in rows:
        assert r.suite == "libero_spatial" and r.init_index == 1 and r.init_kind == "official" and r.split == "test"
        assert r.step_limit == 16 and r.wait_steps == 10 and 0 < r.steps <= 16 and r.K == 2
        assert r.checkpoint_sha256 == load_policy_sha(checkpoint) and r.variant == "srwm"
        assert len(r.candidate_noise_seeds) == 2 and r.latency_mean_ms > 0
        assert r.call_budget == (4 if r.rule in ("full_resampling", "suffix_repair") else 0)
    # call accounting: one call per replan for a fixed / random stream, K for the selector, and never
    # more than the budget per replan for resampling and repair; logs add up to the records
    for r in rows:
        if r.rule == "best_fixed":
            continue
        job_key = next(p.stem for p in (out / "logs").glob("*.npz") if _rule_of(p) == (r.rule, r.candidate_id))
        with np.load(out / "logs" / f"{job_key}.npz") as z:
            reps = json.loads(str(z["replans"]))
        assert r.replans == len(reps) and r.generation_calls == sum(x["calls"] for x in reps)
        if r.rule in ("candidate0", "fixed", "random"):
            assert all(x["calls"] == 1 for x in reps)
        elif r.rule == "selector":
            assert all(x["calls"] == 2 for x in reps)
        else:
            assert all(2 <= x["calls"] <= 4 for x in reps)
            assert r.fallbacks == sum(x["origin"].startswith("fallback") for x in reps)
            assert r.threshold_selection_split == "val"
    assert by_rule[("best_fixed", g.best_fixed_id)].fixed_id_selection_split == "val"
    # Oracle@K covers every fixed stream on the same init
    orc = oracle_at_k(rows, 2)
    for r in rows:
        if r.rule in ("candidate0", "fixed"):
            assert orc[(r.variant, r.task_index, r.init_index, r.env_seed)] >= int(r.success)
    # manifest: JSON through records, MCAP with one message per row
    man = R.read_manifest(out)
    assert man.run_config_sha256 == cfg.hash() and man.init_indices == {"0": [1]} and man.call_budget == 4
    from mcap.reader import make_reader

    with open(out / MCAP_NAME, "rb") as f:
        msgs = list(make_reader(f).iter_messages())
    assert len(msgs) == len(rows)

    # resume: nothing redone, nothing duplicated; a lost record is redone once
    with pytest.raises(RunDirError, match="--resume"):
        evaluate(cfg, out, envs=envs)
    assert evaluate(cfg, out, resume=True, envs=envs)["ran"] == 0
    victim = next((out / "rollouts").glob("*__random.rollouts.parquet"))
    victim.unlink()
    s2 = evaluate(cfg, out, resume=True, envs=envs)
    assert s2["ran"] == 1 and s2["rows"] == len(rows)
    keys = [r.key() for r in R.read_rollouts(sorted((out / "rollouts").glob("*.parquet")))]
    assert len(keys) == len(set(keys))

    # ground truth from the stored states
    from srwm.eval.labels_after import label_run

    gt = label_run(out, plots=1)
    assert gt["rollouts"] == 6 and gt["replans"] > 0 and (out / "timelines").is_dir()


def _rule_of(p: Path):
    tail = p.stem.split("__")[-1]
    if tail == "candidate0":
        return ("candidate0", 0)
    if tail.startswith("fixed"):
        return ("fixed", int(tail[5:]))
    return (tail, None)


def load_policy_sha(path):
    from srwm.model.pretrained import load_policy

    return load_policy(path).info["checkpoint_sha256"]


def test_only_cameras_state_and_instruction_reach_the_model(checkpoint, envs):
    """A wrapper records every input the model is given; each is re-derived from the rendered state."""
    from srwm.eval.policy import load_generator
    from srwm.eval.rollout import RolloutSettings, TaskEnv, run_rollout
    from srwm.labeling.sim.env import set_state
    from srwm.inputs import prepare_images

    gen = load_generator(str(checkpoint))
    key = ("libero_spatial", 0, 64, ("agentview", "robot0_eye_in_hand"), True, "none", 0.3)
    te = envs.get(key) or envs.setdefault(key, TaskEnv.make("libero_spatial", 0, 64,
                                                            ["agentview", "robot0_eye_in_hand"]))
    seen = []
    encode = gen.model.encode

    def spy(inputs, *a, **k):
        seen.append(inputs)
        return encode(inputs, *a, **k)

    gen.model.encode = spy
    st = RolloutSettings(K=2, prefix_steps=8, step_limit=16)
    res = run_rollout(te, gen, Rule("selector"), te.init_states[2], 2, 0, st)
    assert len(seen) == len(res.replans) == 2
    allowed = {"images", "state", "instruction_ids", "instruction_mask", "past_actions", "leaf_mask"}
    ids, mask = gen.vocabulary.encode([te.language], gen.config.instruction.max_tokens)
    for inp, rp in zip(seen, res.replans):
        given = {f.name for f in dataclasses.fields(inp) if getattr(inp, f.name) is not None}
        assert given == allowed, given
        assert inp.images.dtype == torch.uint8 and inp.images.shape == (1, 2, 2, 3, 64, 64)
        assert torch.equal(inp.instruction_ids, ids) and torch.equal(inp.instruction_mask, mask)
        assert inp.leaf_mask.sum() == te.spec.n_leaves
        # the newest frame is the dataset renderer's picture of the state at that step, nothing else
        set_state(te.env, res.states[rp.step])
        r = te.observer.renderer
        frame = np.stack([r.render(c) for c in ("agentview", "robot0_eye_in_hand")])
        assert torch.equal(inp.images[0, -1], prepare_images(frame, 64))
        assert torch.allclose(inp.state[0, -1], torch.from_numpy(r.robot_state()))
    # history frames are one segment (4 control steps) apart; past actions are what was executed
    second = seen[1]
    assert torch.allclose(second.past_actions[0, 0], torch.from_numpy(res.actions[4:8]).float())
    os.environ.setdefault("MUJOCO_GL", "egl")


def test_temporal_ensemble_executes_the_mean_of_overlapping_chunks(checkpoint, envs):
    """With [decision] temporal_ensemble, steps 8-15 execute the mean of chunk 0's rows 8-15 and
    chunk 1's rows 0-7 (through the safety layer's bounds); without it, chunk 1's rows as they are."""
    from srwm.eval.policy import load_generator
    from srwm.eval.rollout import RolloutSettings, TaskEnv, run_rollout

    gen = load_generator(str(checkpoint))
    key = ("libero_spatial", 0, 64, ("agentview", "robot0_eye_in_hand"), True, "none", 0.3)
    te = envs.get(key) or envs.setdefault(key, TaskEnv.make("libero_spatial", 0, 64,
                                                            ["agentview", "robot0_eye_in_hand"]))
    generate = gen.model.generate
    for on in (True, False):
        chunks = []

        def spy(*a, **k):
            out = generate(*a, **k)
            chunks.append(out[0, 0].numpy().astype(np.float64))
            return out

        gen.model.generate = spy
        st = RolloutSettings(K=1, prefix_steps=8, step_limit=16, temporal_ensemble=on)
        res = run_rollout(te, gen, Rule("candidate0", 0), te.init_states[2], 2, 0, st)
        assert len(chunks) == 2 and res.steps == 16
        lo, hi = res.safety.low, res.safety.high
        np.testing.assert_allclose(res.actions[:8], np.clip(chunks[0][:8], lo, hi), atol=1e-6)
        want = (chunks[0][8:] + chunks[1][:8]) / 2 if on else chunks[1][:8]
        np.testing.assert_allclose(res.actions[8:], np.clip(want, lo, hi), atol=1e-6)
    gen.model.generate = generate


def test_labels_after_a_run_read_the_states_in_the_rollouts_own_scene(tmp_path, monkeypatch):
    """A sampled placement's reset puts libero_goal's cabinet, stove and wine rack elsewhere than the
    label env's own reset does (1.5 cm at seed 7001), and a flattened state does not hold fixture poses.
    So a rollout's log stores the model's body poses and `label_run` writes them back before reading
    the states."""
    from types import SimpleNamespace

    import srwm.labeling.sim.recorder as recorder
    from srwm.eval.labels_after import label_run
    from srwm.eval.runner import LOGS_SUBDIR, write_log
    from srwm.labeling.sim.env import flat_state, make_env, sample_placement, task_ref
    from srwm.labeling.sim.render import make_build_env

    ref = task_ref("libero_goal", 1)  # "put the bowl on the stove"
    env = make_build_env(ref.bddl_path, 64, ["agentview"])
    fresh = make_env(ref.bddl_path, render=False)  # the env label_run builds
    try:
        sample_placement(env, 7001, settle=1)
        rollout_scene = env.env.sim.model.body_pos.copy()
        assert np.abs(rollout_scene - fresh.env.sim.model.body_pos).max() > 0.005  # else this test proves nothing
        key = "srwm__test_t01_i7001_s0__selector"
        job = SimpleNamespace(key=key, task=1, init=7001, seed=0, rule=SimpleNamespace(name="selector", stream=None))
        res = SimpleNamespace(replans=[], safety=SimpleNamespace(events=[]), success=False, steps=1,
                              states=np.stack([flat_state(env)] * 2), actions=np.zeros((1, 7)))
        write_log(tmp_path / LOGS_SUBDIR / f"{key}.npz", job, res, SimpleNamespace(suite="libero_goal", env=env),
                  {}, TimeBase(16, 2))
    finally:
        env.close()
        fresh.close()
    seen = []
    real = recorder.label_states

    def spy(env, spec, states, *a, **kw):
        seen.append(env.env.sim.model.body_pos.copy())
        return real(env, spec, states, *a, **kw)

    monkeypatch.setattr(recorder, "label_states", spy)
    s = label_run(tmp_path, plots=0)
    assert s["rollouts"] == 1 and len(seen) == 1
    np.testing.assert_array_equal(seen[0], rollout_scene)
