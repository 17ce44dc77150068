"""`srwm-label build` from the other sources and on other task kinds, on tiny inputs.

- source "hdf5": a demo exported by the scripted expert in the test itself is replayed
  from its stored states; every frame is labeled and its sim state is the stored one.
- source "deviation": one rollout becomes one dataset episode per window (pools expert /
  deviation / repair), each carrying its pool and the source episode.
- a fixture task (drawer) next to a pick-and-place task, built with --workers 2.
"""

import json

import numpy as np
import pytest

from srwm.datasets.manifest import load_manifest

pytestmark = pytest.mark.sim

HEAD = """name = "{name}"
source = "{source}"
label_schema_version = "1.2"
fps = 10
image_size = 32
cameras = ["agentview", "robot0_eye_in_hand"]

[[tasks]]
suite = "{suite}"
indices = {indices}

[splits]
placement = "official"  # fixed official init 0: the tests check what its expert rollout does
train = [0]

[episodes]
max_steps = {max_steps}

[negatives]
anchors_per_episode = 1
types = {types}
"""


def _manifest(tmp_path, extra="", *, name, source="expert", suite="libero_spatial", indices=(0,),
              max_steps=300, types=("segment_shuffle",)):
    p = tmp_path / f"{name}.toml"
    p.write_text(HEAD.format(name=name, source=source, suite=suite, indices=list(indices), max_steps=max_steps,
                             types=json.dumps(list(types))) + extra)
    return load_manifest(p)


def _dataset(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = json.loads((root / "meta" / "srwm.json").read_text())
    ds = LeRobotDataset(meta["repo_id"], root=root)
    eps = [json.loads(l) for l in (root / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    return ds, ds.hf_dataset.with_format("numpy"), eps


def _parquet(root, key):
    """A column as stored (LeRobot's numpy view of the hf dataset casts float64 to float32)."""
    import pyarrow.parquet as pq

    t = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0], columns=[key])
    return np.stack(t.column(key).to_pylist())


def _col(hf, key, rows=None):
    v = np.stack(list(hf[key])) if not isinstance(hf[key], np.ndarray) else np.asarray(hf[key])
    return v if rows is None else v[rows]


@pytest.fixture(scope="module")
def expert_demo(tmp_path_factory):
    """An HDF5 demo of libero_spatial task 0, exported by the scripted expert."""
    from srwm.labeling.sources.expert import solve_task
    from srwm.labeling.sources.hdf5 import episode_from_expert, write_demo_file

    from srwm.labeling.sim.scene import capture_scene

    env, spec, bddl, ep = solve_task("libero_spatial", 0, max_steps=300)
    scene = capture_scene(env)  # the model the demo was recorded in, stored as LIBERO demos do
    env.close()
    assert ep.success
    d = tmp_path_factory.mktemp("demos")
    demo = episode_from_expert(ep, pool="expert", source_episode="libero_spatial/0/init0",
                               model_file=scene["model_xml"])
    return write_demo_file(d / "spatial0.hdf5", [demo], bddl_path=bddl), ep, scene


def test_hdf5_source_replays_stored_states(tmp_path, expert_demo):
    from srwm.datasets.provenance import read_provenance
    from srwm.datasets.writer import build_dataset

    path, ep, expert_scene = expert_demo
    m = _manifest(tmp_path, f'\n[hdf5]\npaths = ["{path}"]\n', name="h5", source="hdf5")
    out = build_dataset(m, tmp_path / "h5")
    ds, hf, eps = _dataset(out)
    T = ep.length  # stored states; T - 1 actions between them
    assert ds.num_episodes == 1 and ds.num_frames == (T - 1) // 2
    sim = _parquet(out, "observation.sim_state")
    n = int(_col(hf, "observation.sim_state_len")[0])
    np.testing.assert_array_equal(sim[:, :n], ep.states[: 2 * ds.num_frames: 2])  # exactly the stored states
    sub = _col(hf, "action.substeps").reshape(-1, 7)
    np.testing.assert_allclose(sub, ep.actions[: len(sub)], atol=1e-6)
    assert _col(hf, "mask.predicate")[:, 0].all() and _col(hf, "label.conjunction")[-1] == 1
    assert _col(hf, "mask.phase").mean() > 0.5
    e = eps[0]
    assert e["pool"] == "expert" and e["source_episode"] == "libero_spatial/0/init0"
    assert e["source_info"]["demo"] == "demo_0" and e["success"]
    from srwm.labeling.sim.scene import load_episode_scene

    # labeled in the demo's own scene (its model_file), not in whatever the build env's reset drew
    np.testing.assert_allclose(load_episode_scene(out, 0).body_pos, expert_scene["body_pos"], atol=1e-6)
    prov = read_provenance(out / "provenance.mcap")
    assert prov["metadata"]["srwm.provenance"]["hash.hdf5.spatial0.hdf5"]
    assert prov["episodes"][0]["hdf5"] == {"file": str(path), "demo": "demo_0"}


def test_hdf5_of_another_task_fails_before_writing(tmp_path, expert_demo):
    from srwm.datasets.build_plan import BuildError
    from srwm.datasets.writer import build_dataset, staging_dir

    path, _, _ = expert_demo
    m = _manifest(tmp_path, f'\n[hdf5]\npaths = ["{path}"]\n', name="h5bad", source="hdf5", indices=(1,))
    with pytest.raises(BuildError, match=r"spatial0.hdf5 records BDDL .* which is no task"):
        build_dataset(m, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not staging_dir(tmp_path / "out").exists()


def test_deviation_source_writes_one_episode_per_window(tmp_path):
    import pyarrow.parquet as pq

    from srwm.datasets.provenance import read_provenance
    from srwm.datasets.writer import build_dataset

    m = _manifest(tmp_path, '\n[deviation]\nkinds = ["early_release"]\nstart = 30\nduration = 15\n',
                  name="dev", source="deviation", suite="libero_object", indices=(1,), max_steps=700)
    out = build_dataset(m, tmp_path / "dev")
    ds, hf, eps = _dataset(out)
    assert [e["pool"] for e in eps] == ["expert", "deviation", "repair"] and ds.num_episodes == 3
    assert len({e["source_episode"] for e in eps}) == 1 and eps[0]["source_info"]["violation"] == "grasp_lost"
    w = [e["window"] for e in eps]
    assert w[0]["frame_end"] == w[1]["frame_start"]  # expert prefix, then the deviation
    assert w[2]["frame_start"] < w[1]["frame_end"] <= w[2]["frame_end"]  # repair: prefix tail + suffix
    assert [e["frames"] for e in eps] == [x["frame_end"] - x["frame_start"] for x in w]
    # overlapping windows hold the same frames of the one rollout
    ep_idx = _col(hf, "episode_index")
    sim = _parquet(out, "observation.sim_state")
    f = w[1]["frame_end"] - 1  # last deviation frame, also inside the repair window
    np.testing.assert_array_equal(sim[ep_idx == 1][f - w[1]["frame_start"]], sim[ep_idx == 2][f - w[2]["frame_start"]])
    assert eps[2]["success"] and _col(hf, "label.conjunction")[ep_idx == 2][-1] == 1
    neg = pq.read_table(out / "negatives.parquet").to_pylist()
    assert neg and all(r["episode_index"] != 1 for r in neg)  # no anchor inside the injected deviation
    for r in neg:
        assert 0 <= r["anchor_frame"] < eps[r["episode_index"]]["frames"]
    msgs = read_provenance(out / "provenance.mcap")["episodes"]
    assert [x["pool"] for x in msgs] == ["expert", "deviation", "repair"]
    assert all(x["source_episode"] == eps[0]["source_episode"] for x in msgs)


def test_fixture_task_beside_pick_place_with_workers(tmp_path):
    """libero_goal 0 (open the middle drawer) and libero_goal 8 (bowl on plate), 2 workers."""
    from srwm.datasets import schema
    from srwm.datasets.writer import build_dataset

    m = _manifest(tmp_path, name="fx", suite="libero_goal", indices=(0, 8), max_steps=400,
                  types=("segment_shuffle", "release_timing"))
    out = build_dataset(m, tmp_path / "fx", workers=2)
    ds, hf, eps = _dataset(out)
    assert ds.num_episodes == 2 and [e["task_index"] for e in eps] == [0, 1]
    for e in (0, ds.num_episodes - 1):  # frames of both workers' episodes decode
        x = ds[int(np.flatnonzero(_col(hf, "episode_index") == e)[-1])]
        assert float(x["observation.images.image"].std()) > 0.01
    rows = _col(hf, "episode_index") == 0
    drawer = eps[0]
    assert drawer["success"] and drawer["taskspec"]["goal_leaves"][0]["fixture"] is not None
    phases = {schema.PHASES[p] for p in _col(hf, "label.phase", rows)[_col(hf, "mask.phase", rows) > 0]}
    assert {"interact", "transition"} <= phases and not phases & {"grasp", "transport", "align"}
    assert _col(hf, "label.fixture_joint", rows)[:, 0].min() < -0.1  # the drawer slid open
    # the binding target is the drawer part: its projection moves as the drawer opens
    names = list(drawer["taskspec"]["objects"]) + list(drawer["taskspec"]["fixtures"])
    assert names[int(_col(hf, "label.target_id", rows)[0, 0])] == drawer["taskspec"]["goal_leaves"][0]["fixture"]["body"]
    c = _col(hf, "label.target_center.agentview", rows)[:, 0]
    assert np.linalg.norm(c[-1] - c[0]) > 0.5
    assert eps[1]["success"] and eps[1]["taskspec"]["goal_leaves"][0]["predicate"] == "on"


@pytest.mark.parametrize("suite,task_id,init,tail_kept", [
    ("libero_object", 1, 0, True),  # in the basket while still held: the tail lets go
    # the caddy compartment's box starts 3 mm above its floor: the book is in only while held
    ("libero_10", 5, 3, False),
])
def test_expert_release_tail_never_undoes_success(suite, task_id, init, tail_kept):
    from types import SimpleNamespace

    from srwm.datasets.sources import ExpertSource
    from srwm.labeling.sim.env import set_state
    from srwm.labeling.sources.env import make_env, task_bddl, task_init_states
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl(suite, task_id)
    env = make_env(path)
    try:
        ep = next(ExpertSource().episodes(env, load_spec(path), task_init_states(suite, task_id)[init],
                                          SimpleNamespace(seed=0)))
        assert ep.info["expert_success"] and ep.success
        assert ep.info["release_tail"] == tail_kept
        assert len(ep.actions) + 1 == len(ep.states)
        if tail_kept:
            assert ep.actions[-1, 6] < 0  # the episode ends with the hand open
        set_state(env, ep.states[-1])
        assert env.env._check_success()
    finally:
        env.close()
