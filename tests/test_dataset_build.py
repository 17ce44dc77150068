"""`srwm-label build` on the smoke manifest, end to end through the simulator.

The session's smoke build (conftest `smoke_dataset`); a second, interrupted-then-resumed build checks that an
interrupted build leaves nothing at the output path and that rebuilding is deterministic.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from srwm.datasets import schema
from srwm.datasets.manifest import load_manifest
from srwm.datasets.provenance import read_provenance

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "data_manifests" / "smoke.toml"

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def smoke(smoke_dataset):
    return smoke_dataset  # conftest's session build of data_manifests/smoke.toml


def _load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("srwm/smoke", root=root)


def _label_arrays(root):
    hf = _load(root).hf_dataset.with_format("numpy")
    return {k: np.asarray(hf[k]) for k in hf.column_names if k.startswith(("label.", "mask."))}


def test_loads_offline_and_frames_decode(smoke, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    ds = _load(smoke)
    assert ds.num_episodes == 1 and ds.num_frames > 20
    assert ds.fps == 10
    for i in (0, ds.num_frames - 1):
        x = ds[i]
        for key in ("observation.images.image", "observation.images.image2"):
            img = x[key]
            assert tuple(img.shape) == (3, 64, 64)
            assert float(img.std()) > 0.01  # a real picture, not a blank frame
        assert x["observation.state"].shape == (8,) and x["action"].shape == (7,)
    assert not (smoke.parent / f".{smoke.name}.partial").exists()


def test_every_feature_label_and_mask_present(smoke):
    ds = _load(smoke)
    feats = schema.features(["agentview", "robot0_eye_in_hand"], 64, 1, 2)
    for k in feats:
        assert k in ds.meta.features, k
    labels = [k for k in ds.meta.features if k.startswith("label.")]
    assert labels and all(f"mask.{k[6:]}" in ds.meta.features for k in labels)
    info = json.loads((smoke / "meta" / "info.json").read_text())
    assert info["features"]["label.phase"]["info"]["label_schema_version"] == schema.SCHEMA_VERSION
    arr = _label_arrays(smoke)
    assert arr["mask.predicate"][:, 0].all() and not arr["mask.predicate"][:, 1:].any()
    assert arr["label.conjunction"][-1] == 1  # the expert solved it
    assert set(np.unique(arr["label.phase"])) <= set(range(len(schema.PHASES)))
    assert (arr["mask.target_center.agentview"][:, 0] == 1).mean() > 0.9
    eps = [json.loads(l) for l in (smoke / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    assert eps[0]["pool"] == "expert" and eps[0]["taskspec"]["goal_leaves"][0]["predicate"] == "on"


def test_sim_state_replays_to_the_labels(smoke):
    """observation.sim_state is stored float64 (padded, with its true length) in the plain parquet."""
    import pyarrow.parquet as pq

    hf = pq.read_table(sorted((smoke / "data").rglob("*.parquet"))[0]).to_pandas()
    s = np.stack(hf["observation.sim_state"].to_numpy())
    n = np.stack(hf["observation.sim_state_len"].to_numpy()).reshape(-1)
    assert s.dtype == np.float64 and (n == n[0]).all() and n[0] <= s.shape[1]
    assert np.isfinite(s[:, : n[0]]).all()
    sub = np.stack([np.stack(x) for x in hf["action.substeps"]])
    np.testing.assert_allclose(sub[:, 0], np.stack(hf["action"].to_numpy()))


def test_provenance_lists_manifest_and_episodes(smoke):
    from mcap.reader import make_reader

    with open(smoke / "provenance.mcap", "rb") as f:
        r = make_reader(f)
        atts = {a.name: a.data for a in r.iter_attachments()}
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        msgs = [json.loads(m.data) for _, _, m in r.iter_messages()]
    m = load_manifest(SMOKE)
    assert json.loads(atts["manifest.json"])["name"] == "smoke"
    flat = meta["srwm.provenance"]
    assert flat["manifest.hash"] == m.hash() and flat["label_schema_version"] == schema.SCHEMA_VERSION
    assert any(k.startswith("hash.bddl.") for k in flat) and any(k.startswith("hash.init_states.") for k in flat)
    assert len(msgs) == 1 and msgs[0]["success"] and msgs[0]["frames"] == _load(smoke).num_frames
    assert 0 < msgs[0]["coverage"]["phase"] <= 1


def test_negatives_table_executed(smoke):
    import pyarrow.parquet as pq

    rows = pq.read_table(smoke / "negatives.parquet").to_pylist()
    types = {r["type"] for r in rows}
    # release_timing needs a release: the episode ends with the gripper opening (the
    # expert's own release, else the source's release tail after LIBERO's success)
    assert set(schema.DEFAULT_NEGATIVE_TYPES) == types  # the expert-driven types are built by name only
    for r in rows:
        assert len(r["actions"]) == r["chunk"] * 7 and r["episode_index"] == 0
        assert len(r["neg_phase"]) == r["segments"] and len(r["neg_predicate"]) == r["segments"] * schema.MAX_LEAVES
        assert r["executed"] and isinstance(r["same_outcome"], bool)
        assert r["replay_error"] < 0.05  # stored states replay (qpos, metres / radians)


def test_inspect_and_plot(smoke, tmp_path, capsys):
    from srwm.cli.label import main

    assert main(["inspect", str(smoke), "--episode", "0", "--plot", str(tmp_path / "ep.png")]) == 0
    out = capsys.readouterr().out
    assert "episodes  1" in out and "coverage" in out and "segment_shuffle" in out and "kinematic RankAcc" in out
    assert "(libero_spatial 0)" in out  # the benchmark task beside the dataset's own task index
    assert (tmp_path / "ep.png").stat().st_size > 10_000


def test_interrupted_build_leaves_nothing_then_resume_is_deterministic(smoke, tmp_path, monkeypatch):
    from srwm.datasets import build_write, writer

    m = load_manifest(SMOKE)
    out = tmp_path / "smoke"
    real_write = build_write.write_dataset

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(build_write, "write_dataset", interrupted)  # the write stage calls it through the module
    with pytest.raises(KeyboardInterrupt):
        writer.build_dataset(m, out)
    assert not out.exists()
    stage = writer.staging_dir(out)
    assert list((stage / "cache").glob("episode_*.npz"))
    # resume must reuse the cached episode: the source may not run again
    monkeypatch.setattr(build_write, "write_dataset", real_write)
    from srwm.datasets import build_generate

    monkeypatch.setattr(build_generate, "generate_episode", lambda *a, **k: pytest.fail("episode regenerated"))
    writer.build_dataset(m, out, resume=True)
    assert out.exists() and not stage.exists()
    a, b = _label_arrays(smoke), _label_arrays(out)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    manifest_hash = lambda p: read_provenance(p / "provenance.mcap")["metadata"]["srwm.provenance"]["manifest.hash"]
    assert manifest_hash(smoke) == manifest_hash(out)


def test_unsupported_predicate_fails_before_writing(tmp_path, bddl_root):
    from srwm.labeling.bddl import UnsupportedPredicate
    from srwm.labeling.sim.env import task_ref
    from srwm.datasets.writer import build_dataset, staging_dir

    ref = task_ref("libero_spatial", 0)
    bad = tmp_path / "bad.bddl"
    text = Path(ref.bddl_path).read_text()
    assert "(On " in text
    bad.write_text(text.replace("(On ", "(Above ", 1) if "(:goal" not in text else
                   text[: text.index("(:goal")] + text[text.index("(:goal"):].replace("(On ", "(Above ", 1))
    shutil.copy(ref.init_states_path, tmp_path / "init.npz")
    man = tmp_path / "bad.toml"
    man.write_text(SMOKE.read_text().replace('suite = "libero_spatial"\nindices = [0]',
                                             'bddl = "bad.bddl"\ninit_states = "init.npz"'))
    out = tmp_path / "out"
    with pytest.raises(UnsupportedPredicate, match="bad.bddl"):
        build_dataset(load_manifest(man), out)
    assert not out.exists() and not staging_dir(out).exists()
    from srwm.cli.label import main

    assert main(["build", str(man), "--out", str(out)]) == 2
    assert not out.exists() and not staging_dir(out).exists()


def test_sampled_placement_splits_and_episode_records(smoke):
    """The smoke episode starts from LIBERO's sampler under seed 0: the seed alone reproduces
    its placement (reset twice), which is none of the task's official init states."""
    from srwm.labeling.sim.env import flat_state, load_init_states, make_env, sample_placement, task_ref
    from srwm.labeling.sim.scene import load_episode_scene

    info = json.loads((smoke / "meta" / "info.json").read_text())
    meta = json.loads((smoke / "meta" / "srwm.json").read_text())
    assert info["splits"] == {"train": "0:1"} and meta["splits"] == info["splits"]
    assert (meta["time_base"]["chunk"], meta["time_base"]["segments"]) == (16, 4) and meta["test_inits"] == list(range(10))
    e = json.loads((smoke / "meta" / "srwm_episodes.jsonl").read_text().splitlines()[0])
    assert (e["split"], e["placement"], e["placement_seed"], e["init_index"], e["source"]) == \
        ("train", "sampled", 0, None, "expert")
    assert e["success"] and e["retries"] == 0 and e["scene"] == "meta/srwm_scenes/episode_000000.npz"
    ref = task_ref("libero_spatial", 0)
    assert e["task_language"] == ref.language and e["bddl_language"] != ref.language
    assert _load(smoke).meta.tasks.index[0] == ref.language  # the frame `task` is the benchmark's language
    first = load_episode_scene(smoke, 0).states[0]
    env = make_env(ref.bddl_path, render=False)
    try:
        for _ in range(2):
            sample_placement(env, 0)
            np.testing.assert_array_equal(flat_state(env), first)
        # a demo's saved model XML gives the same body poses (what HDF5 demos carry as model_file)
        from srwm.labeling.sim.scene import body_poses_from_xml

        sc = load_episode_scene(smoke, 0)
        sample_placement(env, 5)  # another layout in the env first
        assert np.abs(env.env.sim.model.body_pos - sc.body_pos).max() > 1e-4
        got = body_poses_from_xml(env, sc.model_xml)
        np.testing.assert_allclose(got["body_pos"], sc.body_pos, atol=1e-6)  # XML: ~7 significant digits
        np.testing.assert_allclose(got["body_quat"], sc.body_quat, atol=1e-6)
        nq = env.env.sim.model.nq
    finally:
        env.close()
    inits = load_init_states(ref)
    # object poses (free joints after the robot's 9 qpos) differ from every official init by > 1 cm
    assert np.abs(inits[:, 10:1 + nq] - first[10:1 + nq]).max(axis=1).min() > 0.01


def test_stats_only_for_continuous_features(smoke):
    stats = json.loads((smoke / "meta" / "stats.json").read_text())
    assert "action" in stats and "observation.state" in stats and "label.fixture_joint" in stats
    for k in ("label.phase", "label.target_id", "mask.predicate", "observation.sim_state_len",
              "observation.sim_state", "label.contact"):
        assert k not in stats, k


def test_sigterm_stops_the_workers_and_leaves_a_resumable_stage(tmp_path):
    """`srwm-label build --workers 2` killed with SIGTERM exits 130 with its worker processes gone (each
    worker runs a whole task; they used to keep running, orphaned), nothing at the output, the stage kept."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import psutil

    from srwm.datasets.writer import staging_dir

    man = tmp_path / "two.toml"
    man.write_text(SMOKE.read_text().replace("indices = [0]", "indices = [0, 1]"))
    out = tmp_path / "two"
    proc = subprocess.Popen([sys.executable, "-m", "srwm.cli.label", "build", str(man), "--out", str(out),
                             "--workers", "2"], env={**os.environ, "MUJOCO_GL": "egl"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        me = psutil.Process(proc.pid)
        deadline = time.time() + 120
        while time.time() < deadline and sum("spawn_main" in " ".join(c.cmdline()) for c in me.children()) < 2:
            time.sleep(0.5)
        workers = me.children(recursive=True)
        assert len(workers) >= 2, "the build never started its workers"
        time.sleep(5)  # inside their first episode
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
    assert proc.returncode == 130, err[-2000:]
    gone, alive = psutil.wait_procs(workers, timeout=15)
    assert not alive, f"workers still running after the build exited: {alive}"
    assert "--resume" in err and not out.exists() and staging_dir(out).exists()


def test_a_task_the_expert_cannot_solve_is_reported_and_the_build_finishes(tmp_path):
    """A manifest with one task the expert cannot solve in the manifest's step budget (libero_10 task 2, the
    stove then the moka pot, takes the expert about 835 steps; the budget is 300) still builds: the solvable
    task's episode is written, the other task's source episode is dropped after its retries, and the build
    summary and `srwm-label inspect` name that task with the reason."""
    from srwm.datasets.inspect import summary
    from srwm.datasets.writer import build_dataset

    man = tmp_path / "unsolved.toml"
    text = SMOKE.read_text().replace('indices = [0]\n', 'indices = [0]\n\n[[tasks]]\nsuite = "libero_10"\nindices = [2]\n', 1)
    assert text.count("[[tasks]]") == 2 and "max_steps = 300" in text
    man.write_text(text)
    out = build_dataset(load_manifest(man), tmp_path / "unsolved", log=lambda *a: None)

    ds = _load(out)
    assert ds.num_episodes == 1  # the libero_spatial episode, not the dropped one
    b = json.loads((out / "meta" / "srwm.json").read_text())["build"]
    assert b["failed_source_episodes"] == 1 and b["retries"] == 2  # smoke's max_retries
    (t,) = b["failed_by_task"]
    assert (t["suite"], t["task_id"], t["failed"], t["of"]) == ("libero_10", 2, 1, 1), t
    assert t["reasons"] and all("not solved" in r or "step" in r for r in t["reasons"]), t["reasons"]
    report = summary(out)
    assert "libero_10 task 2: 1/1 source episodes dropped" in report, report
    dropped = [e for e in read_provenance(out / "provenance.mcap")["episodes"] if e.get("dropped")]
    assert [(e["suite"], e["task_id"], e["retries"]) for e in dropped] == [("libero_10", 2, 2)], dropped
