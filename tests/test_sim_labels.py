"""Signals and labels from the real LIBERO simulator, frame by frame, against LIBERO's native evaluator."""

import numpy as np
import pytest

from srwm.labeling import events as ev
from srwm.labeling.bddl import parse_bddl
from srwm.labeling.fixtures import resolve_fixture_joints
from srwm.labeling.sim.env import load_init_states, make_env, reset_to, task_ref
from srwm.labeling.sim.recorder import EpisodeRecorder, label_states

pytestmark = pytest.mark.sim


def _setup(suite, index, init=0):
    ref = task_ref(suite, index)
    spec = resolve_fixture_joints(parse_bddl(ref.bddl_path))
    env = make_env(ref.bddl_path, render=False)
    reset_to(env, load_init_states(ref)[init])
    return env, spec, EpisodeRecorder(env, spec)


def _native(env, spec):
    e = env.env
    return [bool(e._eval_predicate([lf.predicate, *lf.args])) for lf in spec.goal_leaves], bool(e._check_success())


def _check_native(env, spec, fr):
    truth, success = _native(env, spec)
    assert list(fr.predicate) == truth
    assert fr.success == success


@pytest.fixture(scope="module")
def grasp_episode():
    """libero_object task 0 (alphabet soup -> basket), init 0: approach, close, lift, open."""
    env, spec, rec = _setup("libero_object", 0)
    e = env.env
    leaf = spec.goal_leaves[0]
    body = e.obj_body_id[leaf.target]
    phases = []

    def step(a, tag):
        env.step(a)
        fr = rec.record()
        _check_native(env, spec, fr)
        phases.append(tag)
        return fr

    def goto(p, grip, tag, n=60):
        for _ in range(n):
            d = p - rec.reader.read().eef_pos
            if np.linalg.norm(d) < 0.006:
                break
            step(np.r_[np.clip(d / 0.05 * 1.5, -1, 1), 0, 0, 0, grip], tag)

    fr = rec.record()
    _check_native(env, spec, fr)
    phases.append("start")
    obj = e.sim.data.body_xpos[body].copy()
    goto(obj + [0, 0, 0.10], -1, "above")
    goto(obj, -1, "down")
    for _ in range(12):
        step(np.r_[0, 0, 0, 0, 0, 0, 1.0], "close")
    goto(obj + [0, 0, 0.15], 1, "lift")
    for _ in range(12):
        step(np.r_[0, 0, 0, 0, 0, 0, -1.0], "open")
    goto(rec.reader.read().eef_pos + [0, 0, 0.10], -1, "retreat")
    yield env, spec, rec, np.array(phases)
    env.close()


def test_contact_grasp_follow_the_physics(grasp_episode):
    env, spec, rec, tags = grasp_episode
    sig = rec.signals()
    lab = rec.labels()
    c = sig.contact[:, 0]
    assert not c[tags == "start"].any() and not c[tags == "above"].any()
    assert c[tags == "close"][-3:].all() and c[tags == "lift"].all()
    assert not c[tags == "retreat"][-3:].any()
    lift = tags == "lift"
    assert lab.grasp[lift].all() and lab.grasp_mask[lift].all()
    # object followed the gripper up
    assert sig.target_pos[lift][-1, 0, 2] - sig.target_pos[lift][0, 0, 2] > 0.08
    # before contact: defined negative; at contact onset: masked (transient), never a negative
    assert lab.grasp_mask[tags == "above"].all() and not lab.grasp[tags == "above"].any()
    onset = int(np.argmax(c))
    assert not lab.grasp_mask[onset]
    retreat = tags == "retreat"
    assert not lab.grasp[retreat][-3:].any() and lab.grasp_mask[retreat][-3:].all()
    # the FSM reads approach, then grasp/transport once the grasp is stable
    assert (lab.phase[tags == "above"] == ev.APPROACH).all()
    assert set(lab.phase[lift]) <= {ev.GRASP, ev.TRANSPORT} and ev.TRANSPORT in lab.phase[lift]
    # nothing was put in the basket
    assert not lab.predicate.any() and not lab.conjunction.any() and lab.conjunction_mask.all()


def test_stored_states_relabel_identically(grasp_episode):
    env, spec, rec, _ = grasp_episode
    sig, lab = label_states(env, spec, np.stack(rec.states))
    ref = rec.labels()
    for k, v in ref.arrays().items():
        np.testing.assert_array_equal(v, lab.arrays()[k], err_msg=k)


def _drive_joint(env, rec, spec, joint, values):
    """Move an articulated fixture joint through `values` (one frame each), physics stepping."""
    sim = env.env.sim
    adr = sim.model.get_joint_qpos_addr(joint)
    out = []
    for v in values:
        sim.data.qpos[adr] = v
        sim.data.qvel[sim.model.get_joint_qvel_addr(joint)] = 0.0
        sim.forward()
        fr = rec.record()
        _check_native(env, spec, fr)
        out.append(float(sim.data.qpos[adr]))
    return np.array(out)


def test_drawer_open_fixture_labels_match_native():
    env, spec, rec = _setup("libero_goal", 0)  # open the middle drawer of the cabinet
    (leaf,) = spec.goal_leaves
    assert leaf.predicate == "open" and leaf.fixture.kind == "drawer"
    joint = leaf.fixture.joints[0]
    m = env.env.sim.model._model
    # the leaf's target is the middle drawer the joint moves, not the whole cabinet
    assert m.body(int(rec.reader._target_body[0])).name == "wooden_cabinet_1_cabinet_middle"
    q = _drive_joint(env, rec, spec, joint, np.linspace(0.004, -0.16, 17))
    lab = rec.labels()
    sig = rec.signals()
    np.testing.assert_allclose(sig.fixture_joint[:, 0], q)
    # LIBERO's WoodenCabinet: open below -0.14, closed above 0.0; in between neither (masked)
    st, m = lab.fixture_state[:, 0], lab.fixture_state_mask[:, 0]
    assert st[0] == 0 and m[0]
    assert (st[q < -0.14] == 1).all() and m[q < -0.14].all()
    assert not m[(q <= 0.0) & (q >= -0.14)].any()
    assert (lab.predicate[:, 0] == (q < -0.14)).all()
    t_est = int(np.argmax(q < -0.14))
    assert lab.establish[t_est, 0] and lab.establish.sum() == 1
    assert lab.preserve_mask[t_est + 1:, 0].all() and lab.preserve[t_est + 1:, 0].all()
    assert ev.TRANSITION in lab.phase[1:t_est]
    env.close()


def test_stove_turn_on_and_microwave_close_match_native():
    env, spec, rec = _setup("libero_goal", 7)  # turn on the stove
    (leaf,) = spec.goal_leaves
    assert leaf.predicate == "turnon" and leaf.fixture.kind == "stove"
    q = _drive_joint(env, rec, spec, leaf.fixture.joints[0], np.linspace(0.0, 1.0, 11))
    lab = rec.labels()
    assert (lab.predicate[:, 0] == (q >= 0.5)).all() and lab.predicate[-1, 0]
    assert (lab.fixture_state[q >= 0.5, 0] == 1).all()
    env.close()
    env, spec, rec = _setup("libero_10", 9)  # mug in the microwave and close it
    leaf = next(lf for lf in spec.goal_leaves if lf.predicate == "close")
    assert leaf.fixture.kind == "microwave"
    joint = next(j for j in leaf.fixture.joints if "microjoint" in j)
    q = _drive_joint(env, rec, spec, joint, np.linspace(-1.5, 0.0, 16))
    lab = rec.labels()
    i = leaf.index
    assert (lab.predicate[:, i] == (q > -0.005)).all() and lab.predicate[-1, i]
    assert (lab.fixture_state[q < -1.3, i] == 1).all()  # open by LIBERO's range
    env.close()


def test_unsupported_leaf_recorded_with_mask_zero(tmp_path):
    ref = task_ref("libero_10", 2)  # turn on the stove and put the moka pot on it
    text = open(ref.bddl_path).read().replace("(Turnon flat_stove_1)", "(Heat flat_stove_1)")
    bad = tmp_path / "heat.bddl"
    bad.write_text(text)
    spec = resolve_fixture_joints(parse_bddl(bad, strict=False))
    env = make_env(ref.bddl_path, render=False)
    reset_to(env, load_init_states(ref)[0])
    rec = EpisodeRecorder(env, spec)
    for _ in range(3):
        env.step([0, 0, 0, 0, 0, 0, -1])
        fr = rec.record()
        on = env.env._eval_predicate(["on", "moka_pot_1", "flat_stove_1_cook_region"])
        assert fr.predicate[1] == on and not fr.success
    lab = rec.labels()
    assert not lab.predicate_mask[:, 0].any() and lab.predicate_mask[:, 1].all()
    assert not lab.conjunction_mask.any()
    env.close()


def _phase_runs(phase):
    return [int(p) for i, p in enumerate(phase) if i == 0 or p != phase[i - 1]]


@pytest.mark.parametrize("suite,task,expected", [
    ("libero_goal", 0, [ev.APPROACH, ev.INTERACT, ev.TRANSITION, ev.RELEASE, ev.COMPLETE]),  # open the drawer
    ("libero_goal", 8, None),  # put the bowl on the plate
])
def test_expert_episode_labels_match_native_and_read_in_order(suite, task, expected):
    """The shipped scripted expert acts; every stored frame is relabeled and checked against LIBERO."""
    from srwm.labeling.sim.env import set_state
    from srwm.labeling.sources.expert import solve_task

    env, spec, _, episode = solve_task(suite, task, 0)
    assert episode.success
    sig, lab = label_states(env, spec, episode.states)
    stride = max(1, len(episode.states) // 40)
    for t in range(0, len(episode.states), stride):
        set_state(env, episode.states[t])
        truth, _ = _native(env, spec)
        assert [bool(x) for x in sig.satisfied[t]] == truth, t
    assert lab.conjunction[-1] and lab.phase[-1] == ev.COMPLETE
    assert lab.phase_valid[lab.phase_valid_mask].all()
    runs = _phase_runs(lab.phase)
    if expected is not None:
        assert runs == expected
    else:
        # pick-and-place: first grasp before any transport, align before release, release before complete
        assert runs[0] == ev.APPROACH and runs[-2:] == [ev.RELEASE, ev.COMPLETE]
        assert runs.index(ev.GRASP) < runs.index(ev.TRANSPORT) < runs.index(ev.ALIGN) < runs.index(ev.RELEASE)
        # transport frames whose phase is defined; a rim slipping in the closed hand is masked, not "dropped"
        assert lab.grasp[(lab.phase == ev.TRANSPORT) & lab.phase_mask].all()
    assert lab.establish.sum() == 1
    env.close()
