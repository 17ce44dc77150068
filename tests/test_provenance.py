"""provenance.mcap round trip through mcap's own reader (no simulator)."""

import json
from pathlib import Path

from mcap.reader import make_reader

from srwm.datasets.manifest import load_manifest
from srwm.datasets.provenance import EPISODE_TOPIC, read_provenance, write_provenance
from srwm.datasets.schema import SCHEMA_VERSION

ROOT = Path(__file__).resolve().parents[1]


def _records(n):
    return [dict(episode=dict(index=i, init_index=i, split="train", seed=i, k=0), dataset_episode=i,
                 task_index=0, suite="libero_spatial", task_id=0, language="pick", success=bool(i % 2),
                 pool="expert", steps=10, frames=5, coverage={"phase": 0.5}) for i in range(n)]


def test_mcap_round_trip(tmp_path):
    m = load_manifest(ROOT / "data_manifests" / "smoke.toml")
    hashes = {"manifest": m.hash(), "bddl": {"a.bddl": "ab" * 32}, "init_states": {"a.npz": "cd" * 32}}
    p = tmp_path / "provenance.mcap"
    write_provenance(p, m, _records(3), hashes)
    with open(p, "rb") as f:  # mcap's reader directly
        r = make_reader(f)
        names = [a.name for a in r.iter_attachments()]
        msgs = [json.loads(msg.data) for _, ch, msg in r.iter_messages()]
    assert "manifest.json" in names and "manifest.toml" in names
    assert [x["dataset_episode"] for x in msgs] == [0, 1, 2]
    prov = read_provenance(p)
    assert json.loads(prov["attachments"]["manifest.json"]) == json.loads(json.dumps(m.to_dict()))
    flat = prov["metadata"]["srwm.provenance"]
    assert flat["manifest.hash"] == m.hash()
    assert flat["label_schema_version"] == SCHEMA_VERSION
    assert flat["hash.bddl.a.bddl"] == "ab" * 32 and "package.lerobot" in flat and flat["git_commit"]
    assert prov["episodes"][1]["success"] is True and prov["episodes"][1]["coverage"] == {"phase": 0.5}
    assert all(isinstance(v, str) for v in flat.values())
    assert EPISODE_TOPIC.startswith("/")


def test_build_summary_and_retries_round_trip(tmp_path):
    """Failed source episodes and retries are counted in the provenance (metadata `srwm.build`)."""
    from srwm.datasets.build_summary import build_summary

    m = load_manifest(ROOT / "data_manifests" / "smoke.toml")
    recs = _records(3)
    recs[1].update(retries=2, failures=[dict(attempt=0, placement_seed=1, reason="RuntimeError: no grasp"),
                                        dict(attempt=1, placement_seed=10001, reason="source episode failed")])
    recs[2].update(dataset_episode=None, dropped="RuntimeError: no grasp", frames=0, steps=0, retries=3,
                   failures=[dict(attempt=r, reason="RuntimeError: no grasp") for r in range(3)])
    recs[2]["episode"].update(placement="sampled", placement_seed=20002)
    build = build_summary(recs, {"kept": 4, "dropped_replay": {"segment_shuffle": 1}})
    assert build["failed_source_episodes"] == 1 and build["retries"] == 5 and build["retried_then_succeeded"] == 1
    # the dropped episode is attributed to its benchmark task (inspect prints it), the retried one is not
    assert build["failed_by_task"] == [dict(suite="libero_spatial", task_id=0, language="pick", failed=1, of=3,
                                            reasons=["RuntimeError: no grasp"])]
    p = tmp_path / "provenance.mcap"
    write_provenance(p, m, recs, {"manifest": m.hash()}, build)
    prov = read_provenance(p)
    assert prov["metadata"]["srwm.build"]["retries"] == "5"
    assert prov["metadata"]["srwm.build"]["negatives.dropped_replay.segment_shuffle"] == "1"
    e = prov["episodes"][2]
    assert e["dropped"] == "RuntimeError: no grasp" and e["placement_seed"] == 20002 and e["retries"] == 3
