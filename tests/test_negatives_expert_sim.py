"""The expert-driven negatives (issue 23) built on a real scene: the smoke task (libero_spatial 0, two
black bowls) with `[negatives] types = ["wrong_target", "wrong_goal"]`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "data_manifests" / "smoke.toml"


@pytest.fixture(scope="module")
def expert_negatives(tmp_path_factory):
    import pyarrow.parquet as pq

    from srwm.datasets.manifest import load_manifest
    from srwm.datasets.writer import build_dataset

    tmp = tmp_path_factory.mktemp("expert_negatives")
    man = tmp / "m.toml"
    man.write_text(SMOKE.read_text().replace("anchors_per_episode = 1\n", 'anchors_per_episode = 2\n'
                                             'types = ["wrong_target", "wrong_goal"]\n', 1))
    out = build_dataset(load_manifest(man), tmp / "ds", log=lambda *a: None)
    return pq.read_table(out / "negatives.parquet").to_pylist()


@pytest.mark.sim
def test_wrong_target_and_wrong_goal_are_expert_chunks_executed_with_their_outcomes(expert_negatives):
    from srwm.labeling.sources.expert import ExpertConfig

    rows = expert_negatives
    by = {t: [r for r in rows if r["type"] == t and not r.get("dropped")] for t in ("wrong_target", "wrong_goal")}
    assert by["wrong_target"] and by["wrong_goal"], {r["type"] for r in rows}
    for r in by["wrong_target"]:
        p = json.loads(r["params"])
        # the task's bowl is swapped for the other black bowl of the scene (same category first)
        assert p["target"] != p["wrong_target"] and p["wrong_target"].startswith("akita_black_bowl")
    for r in by["wrong_goal"]:
        p = json.loads(r["params"])
        assert p["wrong_goal"] not in (p["goal"], "akita_black_bowl_1") and p["wrong_goal"] != "plate_1"
    for r in by["wrong_target"] + by["wrong_goal"]:
        neg, pos = np.reshape(r["actions"], (-1, 7)), np.reshape(r["positive_actions"], (-1, 7))
        assert neg.shape == pos.shape == (16, 7) and np.abs(neg - pos).max() > 1e-3
        assert r["executed"] and r["replay_error"] < 0.05 and len(r["neg_phase"]) == r["segments"]
        # real kinematics: the expert's slew limit holds inside the chunk (no seam for a scorer to read)
        assert np.abs(np.diff(neg[:, :6], axis=0)).max() <= ExpertConfig().slew + 1e-6
    for t, rs in by.items():  # the outcome differs (at least half of each type, issue 23)
        diff = [r["outcome_diff"] for r in rs]
        assert sum(bool(d) for d in diff) >= 0.5 * len(rs), (t, diff, [r["params"] for r in rs])


@pytest.mark.sim
def test_expert_chunks_follow_the_executed_past_like_the_positive(expert_negatives):
    """At the anchor the negative leaves the last executed action no faster than the expert's slew
    limit: the kinematic scorer's 'continuity with the past' cannot pick the positive."""
    from srwm.labeling.sources.expert import ExpertConfig

    rows = expert_negatives
    slew = ExpertConfig().slew
    for r in rows:
        if r["type"] in ("wrong_target", "wrong_goal") and r["anchor_step"] > 0:
            first = np.reshape(r["actions"], (-1, 7))[0]
            pos_first = np.reshape(r["positive_actions"], (-1, 7))[0]
            # both chunks start within one slew step of the same executed action
            assert np.abs(first[:6] - pos_first[:6]).max() <= 2 * slew + 1e-6
