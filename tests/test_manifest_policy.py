"""[policy_rollout] manifests (issue 22 item 1): what loads, what is refused, and earlier manifests' hashes."""

from pathlib import Path

import pytest

from srwm.datasets.manifest import ManifestError, load_manifest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "libero_object50_srwm_cpu"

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
def test_registered_manifests_hash_without_the_policy_table(path):
    assert "policy_rollout" not in load_manifest(path).to_dict()


@pytest.mark.parametrize("edit, msg", [
    (("[splits]", "[splits]\nplacement = \"official\""), "starts from sampled placements"),
    (("handover_step = 40", "handover_step = 40\nhandover_on = [\"wobble\"]"), "unknown trigger 'wobble'"),
    (("handover_step = 40", "handover_step = 0"), "no hand-over"),
    (("handover_step = 40", "handover_step = 600"), "leaves the expert nothing"),
    (("handover_step = 40", "handover_step = 40\nrule = \"selector\""), "rule 'selector' is not one of"),
    (("handover_step = 40", "handover_step = 40\nhandover = 3"), r"unknown key 'handover' in \[policy_rollout\]"),
    (("handover_step = 40", "handover_step = 40\nphase_backward_steps = 0"), "phase_backward_steps and wrong_contact"),
    (("handover_step = 40", "handover_step = 40\nwrong_contact_steps = 0"), "phase_backward_steps and wrong_contact"),
    ((f'checkpoint = "{CHECKPOINT}"', 'checkpoint = "no/such/run"'), "policy_rollout.checkpoint: not found"),
    ((f'checkpoint = "{CHECKPOINT}"\n', ""), "needs policy_rollout.checkpoint"),
    (('source = "policy_rollout"', 'source = "expert"'), r"\[policy_rollout\] given but source is 'expert'"),
])
def test_bad_policy_rollout_manifests_are_refused(tmp_path, edit, msg):
    with pytest.raises(ManifestError, match=msg):
        _load(tmp_path, BASE.replace(*edit))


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
