"""The one time base: the chunk length H, the segment count J, the control rate and the frame stride.

Every stage counts time in 20 Hz control steps. An action chunk is H control steps cut into J
segments of ``segment_len = H / J`` steps; outcomes are read at the J segment boundaries
``segment_len * (j + 1)`` steps after the chunk's first step; history frames are one segment apart;
a dataset stores one frame every ``stride`` control steps. The labeler's negatives, the training
windows and the evaluator's history all take their boundaries from ``TimeBase.boundaries``.

A dataset stores its time base under one key, ``meta/srwm.json`` ``"time_base"`` (``to_dict``);
``TimeBase.of_dataset`` is the one reader, and also reads the spellings of builds made before that
key (top-level ``chunk`` / ``segments``, else the negatives table's columns).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from srwm.confio import check_keys
from srwm.vocab import CONTROL_HZ


class TimeBaseError(ValueError):
    """A time base that is inconsistent, or a dataset that records none."""


@dataclass(frozen=True)
class TimeBase:
    chunk: int = 16  # H: control steps per action chunk
    segments: int = 4  # J: segments per chunk (outcomes at their ends)
    control_hz: int = CONTROL_HZ
    stride: int = 1  # control steps per stored frame (control_hz / fps); boundaries do not depend on it

    def __post_init__(self):
        if not 1 <= self.segments <= self.chunk:
            raise TimeBaseError(f"time base: need 1 <= segments (J={self.segments}) <= chunk (H={self.chunk})")
        if self.chunk % self.segments:
            raise TimeBaseError(f"time base: chunk H={self.chunk} is not a whole number of J={self.segments} segments")
        if self.stride < 1 or self.control_hz % self.stride:
            raise TimeBaseError(f"time base: stride {self.stride} does not divide the {self.control_hz} Hz control rate")

    @property
    def segment_len(self) -> int:
        """Control steps per segment (H / J)."""
        return self.chunk // self.segments

    @property
    def fps(self) -> float:
        return self.control_hz / self.stride

    def boundaries(self) -> list[int]:
        """The J segment boundaries in control steps after a chunk's first step: [H/J, 2H/J, ..., H]."""
        return self.segment_ends(0, self.segments)[1:]

    def segment_ends(self, start: int, m: int) -> list[int]:
        """Control step `start` and the ends of the m segments that follow it: [start, start + H/J, ...,
        start + m H/J] (a replan's executed segments, m may pass J)."""
        return [start + self.segment_len * j for j in range(m + 1)]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "time_base") -> "TimeBase":
        check_keys(d, cls.__dataclass_fields__, "time_base", where, TimeBaseError)
        return cls(**{k: int(v) for k, v in d.items()})

    @classmethod
    def of_log(cls, meta: dict, where: str = "rollout log") -> "TimeBase":
        """An evaluator rollout log's time base (its meta ``time_base``); logs written before that key
        store only ``segment_len``, all that their segment ends need."""
        if isinstance(meta.get("time_base"), dict):
            return cls.from_dict(meta["time_base"], f"{where} time_base")
        if "segment_len" in meta:
            return cls(chunk=int(meta["segment_len"]), segments=1)
        raise TimeBaseError(f"{where}: records no time_base")

    @classmethod
    def of_dataset(cls, root: str | Path, srwm: dict) -> tuple["TimeBase", str]:
        """A built dataset's time base from its ``meta/srwm.json`` (``srwm``) -> (TimeBase, where it was read)."""
        root = Path(root)
        stride = int(srwm.get("stride", 1))
        tb = srwm.get("time_base")
        if isinstance(tb, dict):
            return cls.from_dict(tb, f"{root}/meta/srwm.json time_base"), "meta/srwm.json time_base"
        if "chunk" in srwm and "segments" in srwm:  # builds before the time_base key
            return cls(int(srwm["chunk"]), int(srwm["segments"]), CONTROL_HZ, stride), "meta/srwm.json"
        neg = root / "negatives.parquet"
        if neg.exists():
            import pyarrow.parquet as pq

            t = pq.read_table(neg, columns=None)
            if {"chunk", "segments"} <= set(t.column_names) and t.num_rows:
                pairs = {(int(a), int(b)) for a, b in zip(t.column("chunk").to_pylist(), t.column("segments").to_pylist())}
                if len(pairs) > 1:
                    raise TimeBaseError(f"{neg}: rows with different chunk/segments {sorted(pairs)}")
                (h, j), = pairs
                return cls(h, j, CONTROL_HZ, stride), "negatives.parquet"
        raise TimeBaseError(f"{root}: the dataset records no time base (meta/srwm.json 'time_base', "
                            "'chunk'/'segments', or negatives.parquet)")


class TimedConfig:
    """A config with a ``time_base`` field (the model's, the training windows'): H, J and the segment length
    as read-only properties, so there is one place each is defined."""

    time_base: TimeBase

    @property
    def chunk_len(self) -> int:
        """H: control steps per action chunk."""
        return self.time_base.chunk

    @property
    def num_segments(self) -> int:
        """J: segments per chunk."""
        return self.time_base.segments

    @property
    def segment_len(self) -> int:
        return self.time_base.segment_len


__all__ = ["CONTROL_HZ", "TimeBase", "TimeBaseError", "TimedConfig"]
