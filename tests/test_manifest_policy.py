"""[policy_rollout] manifests (issue 22 item 1): what loads, what is refused, and earlier manifests' hashes."""

import json
from pathlib import Path

import pytest

from srwm.datasets.manifest import ManifestError, load_manifest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "libero_object50_srwm_cpu"
CALIBRATION = ROOT / "bench" / "records" / "libero_object50_test_calibration" / "calibration.json"  # K = 4
REPAIR = f'handover_step = 40\nrule = "suffix_repair"\nK = 4\ncalibration = "{CALIBRATION}"\ncalibration_generator = "srwm"'

BASE = f'''
name = "p"
source = "policy_rollout"
[[tasks]]
suite = "libero_object"
indices = [0]
[splits]
train = [0, 1]
[policy_rollout]
checkpoint = "{CHECKPOINT}"
handover_step = 40
'''


def _load(tmp_path, text):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return load_manifest(p)


def test_a_policy_rollout_manifest_loads_and_hashes_its_table(tmp_path):
    m = _load(tmp_path, BASE)
    assert m.policy_rollout.handover_step == 40 and m.policy_rollout.rule == "candidate0"
    assert m.require_success  # a rollout the expert cannot finish is never kept
    assert "policy_rollout" in m.to_dict()
    assert _load(tmp_path, BASE.replace("handover_step = 40", "handover_step = 41")).hash() != m.hash()


@pytest.mark.parametrize("path", sorted((ROOT / "data_manifests").glob("*.toml")), ids=lambda p: p.stem)
def test_registered_manifests_hash_without_the_policy_table_unless_they_set_one(path):
    """Manifests registered before [policy_rollout] keep their hashes; one that sets it (a DAgger round) hashes it."""
    assert ("policy_rollout" in load_manifest(path).to_dict()) == ("\n[policy_rollout]" in path.read_text())


@pytest.mark.parametrize("edit, msg", [
    (("[splits]", "[splits]\nplacement = \"official\""), "starts from sampled placements"),
    (("handover_step = 40", "handover_step = 40\nhandover_on = [\"wobble\"]"), "unknown trigger 'wobble'"),
    (("handover_step = 40", "handover_step = 0"), "no hand-over"),
    (("handover_step = 40", "handover_step = 600"), "leaves the expert nothing"),
    (("handover_step = 40", "handover_step = 40\nrule = \"oracle\""), "rule 'oracle' is not one of"),
    (("handover_step = 40", "handover_step = 40\nrule = \"selector\""), "K must be >= 2, got 1"),
    (("handover_step = 40", "handover_step = 40\nrule = \"suffix_repair\"\nK = 4"), "needs policy_rollout.calibration"),
    (("handover_step = 40", f"handover_step = 40\ncalibration = \"{CALIBRATION}\""), "not by rule 'candidate0'"),
    (("handover_step = 40", REPAIR.replace("K = 4", "K = 2")), "calibrated with K=4, the policy rollout has K=2"),
    (("handover_step = 40", REPAIR.replace('= "srwm"', '= "nope"')), "'nope' is not in"),
    (("handover_step = 40", REPAIR.replace(str(CALIBRATION), "no/such.json")), "calibration file not found"),
    (("handover_step = 40", REPAIR.replace("libero_object50_test_calibration/calibration.json",
                                           "libero_object50_test/run_manifest.json")), "malformed calibration"),
    (("libero_object\"", "libero_spatial\""), None),
    (("handover_step = 40", "handover_step = 40\nhandover = 3"), r"unknown key 'handover' in \[policy_rollout\]"),
    (("handover_step = 40", "handover_step = 40\nphase_backward_steps = 0"), "phase_backward_steps and wrong_contact"),
    (("handover_step = 40", "handover_step = 40\nwrong_contact_steps = 0"), "phase_backward_steps and wrong_contact"),
    ((f'checkpoint = "{CHECKPOINT}"', 'checkpoint = "no/such/run"'), "policy_rollout.checkpoint: not found"),
    ((f'checkpoint = "{CHECKPOINT}"\n', ""), "needs one of policy_rollout.checkpoint"),
    (('source = "policy_rollout"', 'source = "expert"'), r"\[policy_rollout\] given but source is 'expert'"),
])
def test_bad_policy_rollout_manifests_are_refused(tmp_path, edit, msg):
    if msg is None:  # a calibration of another suite: the repair manifest on libero_spatial
        text, msg = BASE.replace("handover_step = 40", REPAIR).replace(*edit), "of suite 'libero_object'"
    else:
        text = BASE.replace(*edit)
    with pytest.raises(ManifestError, match=msg):
        _load(tmp_path, text)


def test_a_calibration_made_on_test_inits_is_refused_by_the_build_as_by_the_evaluator(tmp_path):
    """The manifest reads the calibration through the evaluator's own reader (``records.calibration``): one
    made on another split, or on a placement at an official init state, never reaches a build."""
    d = json.loads(CALIBRATION.read_text())
    for edit, msg in (({"split": "test"}, "split='test'"), ({"min_distance_to_official": 0.0}, "coincides")):
        bad = tmp_path / "cal.json"
        bad.write_text(json.dumps({**d, **edit}))
        with pytest.raises(ManifestError, match=f"policy_rollout.calibration: {bad}: .*{msg}"):
            _load(tmp_path, BASE.replace("handover_step = 40", REPAIR.replace(str(CALIBRATION), str(bad))))


def test_a_repair_rule_drives_with_the_calibrated_eta_and_budget_of_its_own_checkpoint(tmp_path):
    """issue 22: the policy side of a DAgger round may deploy what the test run deploys (selector, suffix repair);
    the repair rules take eta and the call budget from a validation calibration of the same checkpoint."""
    import json

    from srwm.eval.handover import policy_driver
    from srwm.eval.rules import Rule

    m = _load(tmp_path, BASE.replace("handover_step = 40", REPAIR))
    assert m.policy_rollout.rule == "suffix_repair" and m.hash() != _load(tmp_path, BASE).hash()
    assert "calibration" in m.to_dict()["policy_rollout"]
    assert "calibration" not in _load(tmp_path, BASE).to_dict()["policy_rollout"]  # earlier tables hash as they did
    g = json.loads(CALIBRATION.read_text())["generators"]["srwm"]
    d = policy_driver(m)
    assert (d.eta, d.max_calls, d.calibrated_sha256) == (g["eta"], g["max_generation_calls"], g["checkpoint_sha256"])
    assert d.rule_of() == Rule("suffix_repair") and d.generator().sha256 == g["checkpoint_sha256"]
    sel = policy_driver(_load(tmp_path, BASE.replace("handover_step = 40", 'handover_step = 40\nrule = "selector"\nK = 2')))
    assert sel.rule_of() == Rule("selector") and sel.eta == float("-inf") and not sel.calibration
    # the LeWM generator's calibration does not calibrate the SR-WM checkpoint
    other = policy_driver(_load(tmp_path, BASE.replace("handover_step = 40", REPAIR.replace('"srwm"', '"lewm_fm"'))))
    with pytest.raises(ValueError, match="calibrated for checkpoint 0b81b8309c39"):
        other.generator()


def test_handover_on_alone_is_a_hand_over(tmp_path):
    m = _load(tmp_path, BASE.replace("handover_step = 40", 'handover_on = ["dropped", "stalled"]'))
    assert m.policy_rollout.handover_step == 0 and m.policy_rollout.handover_on == ("dropped", "stalled")


def test_phase_backward_and_wrong_contact_are_selected_like_the_others_and_their_steps_hash_only_when_set(tmp_path):
    from srwm.datasets.sources import make_source

    m = _load(tmp_path, BASE.replace("handover_step = 40", 'handover_on = ["phase_backward", "wrong_contact"]'))
    assert m.policy_rollout.handover_on == ("phase_backward", "wrong_contact")
    assert (m.policy_rollout.phase_backward_steps, m.policy_rollout.wrong_contact_steps) == (10, 5)
    table = m.to_dict()["policy_rollout"]  # at their defaults: out of the hash, as before the two triggers
    assert "phase_backward_steps" not in table and "wrong_contact_steps" not in table
    set_ = _load(tmp_path, BASE.replace("handover_step = 40", 'handover_on = ["phase_backward", "wrong_contact"]\n'
                                        "phase_backward_steps = 6\nwrong_contact_steps = 3"))
    assert set_.to_dict()["policy_rollout"]["phase_backward_steps"] == 6 and set_.hash() != m.hash()
    src = make_source(set_, policy=lambda *a: {})
    assert (src.handover_on, src.phase_backward_steps, src.wrong_contact_steps) == (("phase_backward", "wrong_contact"),
                                                                                 6, 3)


def test_a_build_without_a_policy_driver_is_refused_before_anything_runs(tmp_path):
    from srwm.datasets.build_plan import BuildError, plan_build

    with pytest.raises(BuildError, match="needs a policy driver"):
        plan_build(_load(tmp_path, BASE))


def _records(tmp_path, step="022500"):
    """One checkpoint's committed validation rollouts (sampled placements 100, 101 of every libero_object task)."""
    import shutil

    src = ROOT / "bench" / "records" / "libero_object50_select" / "srwm"
    dst = tmp_path / "ev"
    (dst / "rollouts").mkdir(parents=True)
    for f in (src / "rollouts").glob(f"srwm@{step}__*"):
        shutil.copy(f, dst / "rollouts" / f.name)
    return dst


RECORDS = BASE.replace(f'checkpoint = "{CHECKPOINT}"', 'records = "{}"')


@pytest.mark.parametrize("splits, msg", [
    ("train = []\nval = [100, 101]", None),
    ("train = [100]", "is of split 'val', the manifest has that placement in 'train'"),
    ("train = []\nval = [100, 102]", "no candidate0 rollout of libero_object task 0 from sampled placement 102"),
])
def test_a_policy_rollout_from_records_needs_one_rollout_of_each_placement_in_its_split(tmp_path, splits, msg):
    text = RECORDS.format(_records(tmp_path)).replace("train = [0, 1]", splits)
    if msg is None:
        m = _load(tmp_path, text)
        assert m.policy_rollout.records and "records" in m.to_dict()["policy_rollout"]
        return
    with pytest.raises(ManifestError, match=msg):
        _load(tmp_path, text)


def test_records_of_test_inits_or_of_several_checkpoints_never_drive_a_build(tmp_path):
    val = "train = []\nval = [100, 101]"
    with pytest.raises(ManifestError, match="rollouts from official init states"):
        _load(tmp_path, RECORDS.format(ROOT / "bench" / "records" / "libero_object50_test").replace("train = [0, 1]", val))
    with pytest.raises(ManifestError, match="candidate0 rollouts of 7 checkpoints"):
        _load(tmp_path, RECORDS.format(ROOT / "bench" / "records" / "libero_object50_select" / "srwm")
              .replace("train = [0, 1]", val))
    with pytest.raises(ManifestError, match="needs one of"):
        _load(tmp_path, BASE.replace("handover_step = 40", f'handover_step = 40\nrecords = "{_records(tmp_path)}"'))
