"""The builder's retry rule on bare objects: a failed or raising source episode is retried
under the next seed (sampled placements, require_success), its reasons kept; never a positive."""

from pathlib import Path

from srwm.datasets.manifest import RETRY_SEED_STRIDE, load_manifest
from srwm.datasets.sources import SourceEpisode
from srwm.datasets.build_generate import _run_source
from srwm.datasets.build_plan import EpisodeJob

SMOKE = Path(__file__).resolve().parents[1] / "data_manifests" / "smoke.toml"


class _Scripted:
    """A source whose attempts raise, fail or succeed in a given order."""

    def __init__(self, outcomes):
        self.outcomes, self.seeds = list(outcomes), []

    def episodes(self, env, spec, init_state, job):
        import numpy as np

        self.seeds.append(job.placement_seed)
        o = self.outcomes.pop(0)
        if isinstance(o, Exception):
            raise o
        yield SourceEpisode(actions=np.zeros((4, 7)), states=np.zeros((5, 3)), success=o, pool="expert")


def _job():
    return EpisodeJob(0, None, "train", 0, 0, placement="sampled", placement_seed=5, source="expert")


def test_exception_and_failure_are_retried_with_next_seeds():
    m = load_manifest(SMOKE)  # max_retries = 2
    src = _Scripted([RuntimeError("grasp skill: no reachable grasp side"), False, True])
    sep, job, failures = _run_source(m, {"expert": src}, None, None, None, _job())
    assert sep is not None and sep.success and job.attempt == 2
    assert src.seeds == [5, 5 + RETRY_SEED_STRIDE, 5 + 2 * RETRY_SEED_STRIDE] and job.placement_seed == src.seeds[-1]
    assert [f["reason"] for f in failures] == ["RuntimeError: grasp skill: no reachable grasp side",
                                               "source episode failed (task not solved)"]


def test_bounded_retries_end_in_a_dropped_episode():
    m = load_manifest(SMOKE)
    src = _Scripted([False, ValueError("unsupported leaf"), False])
    sep, job, failures = _run_source(m, {"expert": src}, None, None, None, _job())
    assert sep is None and len(failures) == 3 == len(src.seeds)
    assert failures[1]["reason"] == "ValueError: unsupported leaf"
