"""near_miss negatives (issue 23 item 3), the parts without a simulator: the hand-over record read from an
episode's cached meta, the anchor chosen from it, and the refusals (naming the file and the episode)."""

import pytest

from srwm.labeling.negatives_nearmiss import NearMissError, near_miss_anchor, near_miss_record

WHERE = "cache/episode_000003.npz (episode 3)"


def chunks(starts, n=8, origin="k0", **odd):
    """Executed chunks at these steps, `n` steps each; `odd`: {step: origin} for some of them."""
    return [dict(step=s, executed=n, origin=odd.get(f"s{s}", origin)) for s in starts]


def meta(reason="dropped", step=44, onset=40, chunk_list=None, source="policy_rollout", windows=None):
    handover = dict(step=step, reason=reason, onset=onset, policy_success=False, recovered=True)
    return dict(episode=dict(index=3, source=source),
                source_info=dict(handover=handover, policy=dict(chunks=chunk_list if chunk_list is not None
                                                                else chunks(range(0, step, 8)))),
                windows=windows if windows is not None else [dict(pool="deviation"), dict(pool="repair")])


def test_the_anchor_is_the_last_model_chunk_start_before_the_onset_with_h_policy_steps_before_the_handover():
    rec = near_miss_record(meta(step=44, onset=40), WHERE)
    assert (rec.handover, rec.reason, rec.onset, rec.window) == (44, "dropped", 40, 0) and rec.violation
    # chunk starts 0, 8, ..., 40; H = 16: 24 + 16 = 40 <= 44 and 24 < 40, 32 + 16 = 48 > 44
    assert near_miss_anchor(rec, H=16, stride=2) == (24, "ok")
    # a stall: the onset long before the hand-over, so the chunk running at the onset is the anchor
    stall = near_miss_record(meta("stalled", step=100, onset=50, chunk_list=chunks(range(0, 100, 8))), WHERE)
    assert near_miss_anchor(stall, H=16, stride=2) == (48, "ok")


def test_a_fallback_chunk_inside_the_span_and_starts_off_the_frame_grid_are_skipped():
    odd = chunks([0, 8, 16, 24, 32, 40], s24="fallback:safe_stop")
    rec = near_miss_record(meta(step=44, onset=40, chunk_list=odd), WHERE)
    # 24 is a fallback; 16 + 16 = 32 overlaps it (24..32), so 8 is the last span of model chunks only
    assert near_miss_anchor(rec, H=16, stride=2)[0] == 8
    grid = near_miss_record(meta(step=44, onset=40, chunk_list=chunks([0, 7, 15, 23, 31], n=8)), WHERE)
    assert near_miss_anchor(grid, H=16, stride=2)[0] == 0  # 7, 15, 23 start between frames at stride 2


def test_hand_overs_that_are_no_violation_or_leave_no_room_give_no_anchor_with_the_reason():
    for reason in ("step", "policy_success", "policy_stopped"):
        a, why = near_miss_anchor(near_miss_record(meta(reason, onset=None), WHERE), H=16, stride=2)
        assert a is None and "no violation" in why
    a, why = near_miss_anchor(near_miss_record(meta(step=12, onset=10, chunk_list=chunks([0, 8])), WHERE), 16, 2)
    assert a is None and "16 policy steps before the hand-over (step 12)" in why


def test_episodes_of_other_sources_have_no_record():
    assert near_miss_record(meta(source="expert"), WHERE) is None


@pytest.mark.parametrize("edit, msg", [
    (lambda m: m["source_info"]["handover"].pop("onset"), "records no onset .*rebuild"),
    (lambda m: m["source_info"]["policy"].pop("chunks"), "records no executed chunks .*rebuild"),
    (lambda m: m["source_info"].pop("handover"), "records no hand-over"),
    (lambda m: m["source_info"]["policy"]["chunks"].append({"step": 3}), r"chunks\[6\] is not"),
    (lambda m: m["windows"].append(dict(pool="deviation")), "has 2 deviation windows, expected 1"),
])
def test_a_policy_rollout_record_a_near_miss_cannot_be_read_from_is_refused_naming_the_episode(edit, msg):
    m = meta()
    edit(m)
    with pytest.raises(NearMissError, match=msg) as e:
        near_miss_record(m, WHERE)
    assert str(e.value).startswith(WHERE)


def test_an_onset_outside_the_policy_steps_is_refused():
    rec = near_miss_record(meta(step=44, onset=60), WHERE)
    with pytest.raises(NearMissError, match=r"cache/episode_000003.npz \(episode 3\): onset 60 .* outside \(0, 44\]"):
        near_miss_anchor(rec, 16, 2)


def test_near_miss_needs_a_policy_rollout_manifest_and_is_off_unless_listed(tmp_path):
    from srwm.datasets.manifest import ManifestError, load_manifest
    from srwm.datasets.schema import DEFAULT_NEGATIVE_TYPES, NEGATIVE_TYPES

    assert "near_miss" in NEGATIVE_TYPES and "near_miss" not in DEFAULT_NEGATIVE_TYPES
    assert NEGATIVE_TYPES.index("near_miss") == len(NEGATIVE_TYPES) - 1  # appended: earlier type ids keep theirs
    p = tmp_path / "expert_near_miss.toml"
    p.write_text('name = "x"\n[[tasks]]\nsuite = "libero_object"\nindices = [0]\n'
                 '[negatives]\ntypes = ["segment_shuffle", "near_miss"]\n')
    with pytest.raises(ManifestError, match=f"{p}: negatives.types: 'near_miss' is made from policy rollouts .* "
                                            "source is 'expert'"):
        load_manifest(p)


def test_the_census_counts_per_task_why_policy_rollouts_got_no_near_miss():
    """Dataset records (one per window, as meta/srwm_episodes.jsonl holds them) of five policy rollouts of one
    task and one of another: a near_miss row, no violation, no anchor, an anchor but no row, a record from before
    near_miss; an expert episode is not counted."""
    from srwm.labeling.negatives_nearmiss import near_miss_census

    def records(index, task, m, first_dataset_episode):
        m["episode"]["index"] = index
        return [dict(episode=m["episode"], source_info=m["source_info"], suite="libero_object", task_id=task,
                     language=f"task {task}", window_index=i, window=w, pool=w["pool"],
                     dataset_episode=first_dataset_episode + i) for i, w in enumerate(m["windows"])]

    no_onset = meta()
    no_onset["source_info"]["handover"].pop("onset")
    recs = (records(0, 0, meta(), 0) + records(1, 0, meta("step", onset=None), 2)
            + records(2, 0, meta(step=12, onset=10, chunk_list=chunks([0, 8])), 4) + records(3, 0, meta(), 6)
            + records(4, 0, no_onset, 8) + records(5, 1, meta("policy_success", onset=None), 10)
            + [dict(episode=dict(index=6, source="expert"), suite="libero_object", task_id=0, window_index=0,
                    window=dict(pool="expert"), pool="expert", dataset_episode=12)])
    recs += [{**r, "dataset_episode": None, "dropped": "window of 1 frame(s) < 8"} for r in records(7, 0, meta(), 0)]
    rows = [dict(type="near_miss", episode_index=0), dict(type="segment_shuffle", episode_index=6)]
    t0, t1 = near_miss_census(recs, rows, H=16, stride=2)  # episode 7: none of its windows is in the dataset
    assert (t0["task_id"], t0["episodes"], t0["near_miss"]) == (0, 5, 1)
    assert (t0["no violation"], t0["no anchor"], t0["expert did not finish or replay dropped"], t0["no record"]) \
        == (1, 1, 1, 1)
    assert (t1["task_id"], t1["episodes"], t1["near_miss"], t1["no violation"]) == (1, 1, 0, 1)
