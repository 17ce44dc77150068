"""Temporal ensembling of overlapping chunks (eval.ensemble) and its run-config field: pure logic."""

import numpy as np
import pytest

from srwm.eval.ensemble import TemporalEnsemble


def _chunk(value: float, H: int = 16) -> np.ndarray:
    return np.full((H, 7), value)


def test_first_chunk_passes_through_unchanged():
    ens = TemporalEnsemble()
    c = np.random.default_rng(0).normal(size=(16, 7))
    ens.add(0, c)
    np.testing.assert_allclose(ens.actions(0, 8), c[:8])


def test_overlapping_predictions_are_averaged_with_act_weights():
    ens = TemporalEnsemble(m=0.0)
    ens.add(0, _chunk(0.0))
    ens.add(8, _chunk(1.0))
    # steps 8..15 have two predictions (0 and 1): their mean; steps 16..23 only the new chunk
    np.testing.assert_allclose(ens.actions(8, 8), 0.5)
    ens.add(16, _chunk(2.0))
    np.testing.assert_allclose(ens.actions(16, 8), 1.5)
    ens = TemporalEnsemble(m=1.0)  # older predictions weigh exp(0) = 1, the newer exp(-1)
    ens.add(0, _chunk(0.0))
    ens.add(8, _chunk(1.0))
    w = np.exp(-1.0)
    np.testing.assert_allclose(ens.actions(8, 8), w / (1 + w))


def test_prefix_four_ensembles_up_to_four_chunks_and_drops_expired_ones():
    ens = TemporalEnsemble(m=0.0)
    for i, s in enumerate(range(0, 16, 4)):
        ens.add(s, _chunk(float(i)))
    np.testing.assert_allclose(ens.actions(12, 4), np.mean([0, 1, 2, 3]))
    ens.add(16, _chunk(4.0))  # the chunk made at step 0 ends at 15: dropped
    assert [s for s, _ in ens.chunks] == [4, 8, 12, 16]
    np.testing.assert_allclose(ens.actions(16, 4), np.mean([1, 2, 3, 4]))


def test_steps_past_the_newest_chunk_are_refused():
    ens = TemporalEnsemble()
    ens.add(0, _chunk(0.0))
    with pytest.raises(ValueError, match="step 16"):
        ens.actions(10, 8)


def test_run_config_field_is_off_by_default_and_out_of_the_hash(tmp_path):
    from srwm.eval.protocol import RunConfigError, load_run_config

    base = ('name = "t"\nsuite = "libero_object"\ntasks = [0]\ntest_inits = [0]\n'
            '[[checkpoints]]\nname = "g"\npath = "random:srwm"\n')
    (tmp_path / "a.toml").write_text(base + "[decision]\nK = 1\nrules = [\"candidate0\"]\n")
    (tmp_path / "b.toml").write_text(base + "[decision]\nK = 1\nrules = [\"candidate0\"]\ntemporal_ensemble = true\n")
    a, b = load_run_config(tmp_path / "a.toml"), load_run_config(tmp_path / "b.toml")
    assert not a.decision.temporal_ensemble and b.decision.temporal_ensemble
    assert "temporal_ensemble" not in a.to_dict()["decision"] and b.to_dict()["decision"]["temporal_ensemble"]
    assert a.hash() != b.hash()
    (tmp_path / "c.toml").write_text(base + "[decision]\nK = 1\nrules = [\"candidate0\"]\nensemble_m = inf\n")
    with pytest.raises(RunConfigError, match="ensemble_m"):
        load_run_config(tmp_path / "c.toml")
