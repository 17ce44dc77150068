"""Video encoding without real-time scheduling.

libsvtav1, LeRobot's default video encoder, puts the thread that opens an encoder and every
thread it starts on SCHED_FIFO at priority 99 whenever the process may (root, or CAP_SYS_NICE),
and leaves the caller there after the encoder closes. A build, or any test that writes a
dataset, then runs real-time: on a 2-core machine it starved a training run beside it (and
every process it spawned afterwards inherited the policy). ``normal_scheduling`` drops
CAP_SYS_NICE from the calling thread's effective set while its body runs, so the encoder's
request fails (SVT-AV1 logs "Failed to set thread priority" and goes on at normal priority),
and on exit puts any thread of the process still on a real-time policy back on SCHED_OTHER.
Outside Linux it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

CAP_SYS_NICE = 23
_CAP_VERSION_3 = 0x20080522


class _CapHeader(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _CapData(ctypes.Structure):
    _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32), ("inheritable", ctypes.c_uint32)]


def _libc():
    return ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None


def _caps(libc) -> tuple[_CapHeader, ctypes.Array] | None:
    """This thread's capability sets (two 32-bit words), or None where capget fails."""
    head, data = _CapHeader(_CAP_VERSION_3, 0), (_CapData * 2)()
    return (head, data) if libc.capget(ctypes.byref(head), data) == 0 else None


def _set_effective_nice(libc, on: bool) -> bool:
    """Raise / drop CAP_SYS_NICE in this thread's effective set; True when the set changed."""
    got = _caps(libc)
    if got is None:
        return False
    head, data = got
    bit = 1 << CAP_SYS_NICE
    if not data[0].permitted & bit or bool(data[0].effective & bit) == on:
        return False
    data[0].effective = data[0].effective | bit if on else data[0].effective & ~bit
    return libc.capset(ctypes.byref(head), data) == 0


def reset_realtime_threads() -> int:
    """Every thread of this process on SCHED_FIFO / SCHED_RR -> SCHED_OTHER; returns how many moved."""
    if not hasattr(os, "sched_getscheduler"):
        return 0
    moved = 0
    for tid in os.listdir("/proc/self/task"):
        try:
            if os.sched_getscheduler(int(tid)) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
                moved += 1
        except (ProcessLookupError, PermissionError):  # a thread that ended meanwhile
            continue
    return moved


@contextlib.contextmanager
def normal_scheduling():
    """Run the body (video encoding) unable to take real-time priority; afterwards no thread of the
    process is left real-time."""
    libc = _libc()
    dropped = libc is not None and _set_effective_nice(libc, False)
    try:
        yield
    finally:
        if dropped:
            _set_effective_nice(libc, True)
        if libc is not None:
            reset_realtime_threads()


__all__ = ["normal_scheduling", "reset_realtime_threads"]
