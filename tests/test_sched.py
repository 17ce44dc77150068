"""Video encoding stays off real-time scheduling (srwm.sched): libsvtav1, LeRobot's encoder, puts its
caller and its threads on SCHED_FIFO 99 when the process may, which starved every job beside a build."""

import os

import numpy as np
import pytest

from srwm.sched import normal_scheduling, reset_realtime_threads


def _may_go_realtime() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def _encode_policies() -> set[int]:
    """Scheduling policies of every thread of this process seen while libsvtav1 encodes 4 frames."""
    import av

    seen = set()
    with av.open(os.devnull, "w", format="mp4") as c:
        s = c.add_stream("libsvtav1", rate=10)
        s.width = s.height = 64
        s.pix_fmt = "yuv420p"
        for _ in range(4):
            for p in s.encode(av.VideoFrame.from_ndarray(np.zeros((64, 64, 3), np.uint8), format="rgb24")):
                c.mux(p)
            seen |= {os.sched_getscheduler(int(t)) for t in os.listdir("/proc/self/task")}
        for p in s.encode():
            c.mux(p)
    return seen


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling API")
def test_encoding_inside_normal_scheduling_never_runs_realtime():
    realtime = {os.SCHED_FIFO, os.SCHED_RR}
    with normal_scheduling():
        assert not _encode_policies() & realtime
    assert os.sched_getscheduler(0) not in realtime
    if _may_go_realtime():  # the encoder's own behaviour, which the guard exists for
        try:
            assert _encode_policies() & realtime
        finally:
            reset_realtime_threads()
        assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler") or not _may_go_realtime(),
                    reason="needs the right to take real-time priority (root / CAP_SYS_NICE)")
def test_reset_moves_realtime_threads_back():
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    try:
        assert reset_realtime_threads() >= 1
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
