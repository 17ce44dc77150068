"""LIBERO/robomimic HDF5: expert export -> import -> identical states and labels; clear errors."""

import h5py
import numpy as np
import pytest

from srwm.labeling.sources.hdf5 import (
    DemoFormatError, episode_from_expert, read_demo_file, replay_states, write_demo_file,
)
from srwm.labeling.sources.expert import solve_task as expert_episode


def _labels(env, spec, states):
    """Per-frame native predicate truth + success (and the lead's labels when available)."""
    inner = env.env
    out = []
    for _ in replay_states(env, states):
        out.append([inner._eval_predicate([lf.predicate, *lf.args]) for lf in spec.goal_leaves]
                   + [inner._check_success()])
    return np.array(out)


@pytest.mark.sim
def test_hdf5_round_trip(tmp_path):
    env, spec, bddl, ep = expert_episode("libero_object", 1)
    try:
        assert ep.success
        demo = episode_from_expert(ep, pool="expert", source_episode="libero_object/1/init0")
        path = write_demo_file(tmp_path / "demo.hdf5", [demo], bddl_path=bddl)
        f = read_demo_file(path)
        assert len(f.episodes) == 1 and f.bddl_file_content.startswith("(define")
        assert f.env_args["env_kwargs"]["controller"] == "OSC_POSE"
        back = f.episodes[0]
        np.testing.assert_array_equal(back.actions, ep.actions)
        np.testing.assert_array_equal(back.states, ep.states[: ep.length])
        assert back.attrs["pool"] == "expert" and back.attrs["source_episode"] == "libero_object/1/init0"
        a, b = _labels(env, spec, ep.states[: ep.length]), _labels(env, spec, back.states)
        np.testing.assert_array_equal(a, b)
        assert b[-1, -1] or _labels(env, spec, ep.states[-1:])[0, -1]
        try:
            from srwm.labeling.sim.recorder import label_states
        except ImportError:
            return
        sig_a, lab_a = label_states(env, spec, ep.states[: ep.length])
        sig_b, lab_b = label_states(env, spec, back.states)
        for k, v in vars(sig_a).items():
            if isinstance(v, np.ndarray):
                np.testing.assert_array_equal(v, getattr(sig_b, k), err_msg=k)
    finally:
        env.close()


def _toy(path, T=5, drop=None, bad_states=False):
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        if drop != "actions":
            g.create_dataset("actions", data=np.zeros((T, 7)))
        if drop != "states":
            g.create_dataset("states", data=np.zeros((T - 1 if bad_states else T, 10)))
        g.attrs["num_samples"] = T


def test_missing_key_is_named(tmp_path):
    p = tmp_path / "no_states.hdf5"
    _toy(p, drop="states")
    with pytest.raises(DemoFormatError) as e:
        read_demo_file(p)
    assert "no_states.hdf5" in str(e.value) and "data/demo_0/states" in str(e.value)


def test_inconsistent_lengths(tmp_path):
    p = tmp_path / "bad.hdf5"
    _toy(p, bad_states=True)
    with pytest.raises(DemoFormatError, match="states"):
        read_demo_file(p)


def test_truncated_file(tmp_path):
    p = tmp_path / "ok.hdf5"
    _toy(p, T=2000)
    raw = p.read_bytes()
    t = tmp_path / "truncated.hdf5"
    t.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(DemoFormatError) as e:
        read_demo_file(t)
    assert "truncated.hdf5" in str(e.value)


def test_no_data_group(tmp_path):
    p = tmp_path / "empty.hdf5"
    with h5py.File(p, "w") as f:
        f.create_group("other")
    with pytest.raises(DemoFormatError, match="empty.hdf5: data"):
        read_demo_file(p)
