"""The one time base (srwm/timebase.py): boundaries, refusals, and the one reader of a dataset's."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from srwm.timebase import TimeBase, TimeBaseError


def test_boundaries_segment_len_and_fps():
    tb = TimeBase(16, 4, 20, 2)
    assert tb.segment_len == 4 and tb.boundaries() == [4, 8, 12, 16] and tb.fps == 10.0
    assert TimeBase(12, 3).boundaries() == [4, 8, 12]
    assert TimeBase.from_dict(tb.to_dict()) == tb


@pytest.mark.parametrize("kw, msg", [
    (dict(chunk=10, segments=4), "not a whole number"),
    (dict(chunk=4, segments=5), "segments"),
    (dict(stride=3), "does not divide"),
])
def test_inconsistent_time_bases_are_refused(kw, msg):
    with pytest.raises(TimeBaseError, match=msg):
        TimeBase(**kw)


def test_a_dataset_time_base_is_read_from_its_key_or_older_spellings(tmp_path):
    new = {"time_base": {"chunk": 16, "segments": 4, "control_hz": 20, "stride": 2}, "stride": 2}
    assert TimeBase.of_dataset(tmp_path, new) == (TimeBase(16, 4, 20, 2), "meta/srwm.json time_base")
    old = {"chunk": 8, "segments": 2, "stride": 2, "time_base": "control steps at 20 Hz"}  # builds before the key
    assert TimeBase.of_dataset(tmp_path, old)[0] == TimeBase(8, 2, 20, 2)
    with pytest.raises(TimeBaseError, match="records no time base"):
        TimeBase.of_dataset(tmp_path, {"stride": 2})
    pq.write_table(pa.table({"chunk": [16, 16], "segments": [4, 4]}), tmp_path / "negatives.parquet")
    assert TimeBase.of_dataset(tmp_path, {"stride": 2}) == (TimeBase(16, 4, 20, 2), "negatives.parquet")
    with pytest.raises(TimeBaseError, match="unknown key 'H'"):
        TimeBase.of_dataset(tmp_path, {"time_base": {"H": 16}})
    json.dumps(new)  # the stored form is plain JSON


def test_segment_ends_and_the_rollout_log_reader():
    tb = TimeBase(16, 4)
    assert tb.segment_ends(10, 2) == [10, 14, 18] and tb.segment_ends(0, 0) == [0]
    assert TimeBase.of_log({"time_base": tb.to_dict()}) == tb
    old = TimeBase.of_log({"segment_len": 4})  # logs before the time_base key
    assert old.segment_ends(10, 2) == tb.segment_ends(10, 2)
    with pytest.raises(TimeBaseError, match="x.npz: records no time_base"):
        TimeBase.of_log({}, "x.npz")


def test_model_and_window_configs_carry_one_time_base():
    from srwm.datasets.windows import WindowConfig
    from srwm.model.config import cpu_config

    mc = cpu_config()
    wc = WindowConfig.from_model_config(mc)
    assert wc.time_base is mc.time_base
    assert (mc.chunk_len, mc.num_segments, mc.segment_len) == (wc.chunk_len, wc.num_segments, wc.segment_len) == (16, 4, 4)
