"""Scenes rebuild themselves (issue 14): every stored frame, restored through
`srwm.labeling.sim.scene` into a fresh env, gives the stored labels and images, and each
frame's 20 Hz `action.substeps` replay to the next stored state.

One small build: a fixture task (libero_goal 0, open the middle drawer) and a two-leaf
libero_10 task (3: bowl in the bottom drawer, then close it), short episodes from
sampled placements (a partial episode is enough: the scene is what is tested).
"""

import json

import numpy as np
import pytest

from srwm.datasets.manifest import load_manifest

pytestmark = pytest.mark.sim

MANIFEST = """name = "scn"
source = "expert"
label_schema_version = "1.2"
fps = 10
image_size = 32
cameras = ["agentview", "robot0_eye_in_hand"]

[[tasks]]
suite = "libero_goal"
indices = [0]

[[tasks]]
suite = "libero_10"
indices = [3]

[splits]
placement = "sampled"
train = [1]

[episodes]
max_steps = 80
require_success = false  # short, possibly unfinished episodes: the scene is what is tested

[negatives]
anchors_per_episode = 1
types = ["segment_shuffle"]
"""


@pytest.fixture(scope="module")
def scn(tmp_path_factory):
    from srwm.datasets.writer import build_dataset

    d = tmp_path_factory.mktemp("scn")
    (d / "scn.toml").write_text(MANIFEST)
    return build_dataset(load_manifest(d / "scn.toml"), d / "scn", log=lambda *a: None)


def _frames(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("srwm/scn", root=root)
    hf = ds.hf_dataset.with_format("numpy")
    eps = [json.loads(l) for l in (root / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    return ds, hf, eps


def test_restored_frames_give_stored_labels_and_images(scn):
    from srwm.datasets import schema
    from srwm.labeling.fixtures import resolve_fixture_joints
    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.sim.render import FrameRenderer, make_build_env
    from srwm.labeling.sim.scene import apply_scene, load_episode_scene, restore_frame
    from srwm.labeling.sim.signals import SignalReader

    ds, hf, eps = _frames(scn)
    ep_idx = np.asarray(hf["episode_index"])
    assert len(eps) == 2 and {len(e["taskspec"]["goal_leaves"]) for e in eps} == {1, 2}
    rest_frames = 0
    for e in eps:
        n = e["dataset_episode"]
        rows = np.flatnonzero(ep_idx == n)
        scene = load_episode_scene(scn, n)
        assert scene.frames == len(rows) and scene.ctrl is not None
        spec = resolve_fixture_joints(parse_bddl(scene.info["bddl_path"]))
        env = make_build_env(scene.info["bddl_path"], 32, ["agentview", "robot0_eye_in_hand"])
        try:
            # a fresh env has its own fixture layout: without the scene the cabinet is elsewhere
            assert np.abs(env.env.sim.model.body_pos - scene.body_pos).max() > 1e-4
            apply_scene(env, scene)
            reader, ren = SignalReader(env, spec), FrameRenderer(env, spec, ["agentview", "robot0_eye_in_hand"], 32,
                                                                schema.MAX_LEAVES)
            L = spec.n_leaves
            col = lambda k: np.asarray(hf[k])[rows]
            img_err = []
            for t, r in enumerate(rows):
                restore_frame(env, scene, t, apply=False)
                sig = reader.read()
                np.testing.assert_array_equal(sig.satisfied, col("label.predicate")[t, :L] > 0)
                np.testing.assert_array_equal(sig.contact & sig.contact_valid, col("label.contact_leaf")[t, :L] > 0)
                fx_m = sig.fixture_state >= 0
                np.testing.assert_array_equal(fx_m, col("mask.fixture_state")[t, :L] > 0)
                np.testing.assert_array_equal(sig.fixture_state[fx_m], col("label.fixture_state")[t, :L][fx_m])
                np.testing.assert_allclose(np.nan_to_num(sig.fixture_joint), col("label.fixture_joint")[t, :L],
                                           atol=1e-6)
                np.testing.assert_allclose(ren.robot_state(), col("observation.state")[t], atol=1e-5)
                b = ren.bindings()
                for k in ("label.target_center.agentview", "label.goal_center.agentview",
                          "mask.goal_center.agentview", "label.target_id"):
                    np.testing.assert_allclose(b[k], col(k)[t], atol=1e-4, err_msg=k)
                if t % 20 == 0:  # images: within the video codec's error of the stored frame
                    x = ds[int(r)]["observation.images.image"].numpy().transpose(1, 2, 0) * 255
                    img_err.append(np.abs(ren.render("agentview").astype(np.float32) - x).mean())
            assert max(img_err) < 8.0, img_err
            fleaf = [i for i, lf in enumerate(e["taskspec"]["goal_leaves"]) if lf["fixture"]]
            if fleaf:  # a resting drawer reads closed (by the rest tolerance, flagged), not masked
                at_rest = (col("label.fixture_rest")[:, fleaf] > 0) & (col("mask.fixture_state")[:, fleaf] > 0)
                assert (col("label.fixture_state")[:, fleaf][at_rest] == 0).all()
                rest_frames += int(at_rest.sum())
                assert col("mask.fixture_state")[:, fleaf].mean() >= 0.75
        finally:
            env.close()
    assert rest_frames > 0  # the closed middle drawer before libero_goal 0's expert opens it


def test_substeps_replay_to_the_next_stored_state(scn):
    """Tolerance: max |qpos| error <= REPLAY_TOL (1e-6) on >= 99% of transitions."""
    from srwm.labeling.sim.scene import REPLAY_TOL, load_episode_scene, make_scene_env, restore_frame

    ds, hf, eps = _frames(scn)
    ep_idx = np.asarray(hf["episode_index"])
    sub_all = np.stack(list(hf["action.substeps"]))
    errs = []
    for e in eps:
        n = e["dataset_episode"]
        scene = load_episode_scene(scn, n)
        sub = sub_all[ep_idx == n]
        env = make_scene_env(scn, scene)
        nq = env.env.sim.model.nq
        try:
            for t in range(scene.frames):
                restore_frame(env, scene, t, apply=False)
                for a in sub[t]:
                    env.step(a.astype(np.float64))
                errs.append(np.abs(env.env.sim.get_state().flatten()[1:1 + nq] - scene.states[t + 1][1:1 + nq]).max())
        finally:
            env.close()
    errs = np.array(errs)
    assert len(errs) >= 60  # every transition of both episodes
    assert (errs <= REPLAY_TOL).mean() >= 0.99, (np.median(errs), errs.max())


def test_negatives_run_in_their_own_scene(scn):
    import pyarrow.parquet as pq

    from srwm.labeling.sim.scene import REPLAY_TOL

    rows = pq.read_table(scn / "negatives.parquet").to_pylist()
    meta = json.loads((scn / "meta" / "srwm.json").read_text())
    assert rows and all(r["replay_error"] <= REPLAY_TOL for r in rows)
    assert (meta["time_base"]["chunk"], meta["time_base"]["segments"]) == (16, 4)
    for r in rows:
        assert len(r["neg_fixture_state"]) == r["segments"] * 4 and len(r["neg_phase_valid"]) == r["segments"]
