"""The safety layer between the decision rule and the simulator.

Every chunk goes through it: non-finite actions are replaced by a safe stop, every
action dimension outside the env's bounds is clipped (and counted), and a replan
whose chunk failed acceptance within the call budget gets the registered fallback
-- ``safe_stop`` (hold the pose: zero translation / rotation, gripper command kept)
or ``prior`` (the first-pass candidate 0, still clipped) -- never the rejected
chunk itself. Every clip, stale observation and fallback is an event in the log.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srwm.labeling.sim.env import unwrap_env

@dataclass
class SafetyEvent:
    step: int
    kind: str  # clip | stale | fallback:safe_stop | fallback:prior | nonfinite
    detail: str = ""


@dataclass
class SafetyLayer:
    low: np.ndarray  # (7,) action bounds
    high: np.ndarray
    fallback: str = "safe_stop"
    events: list[SafetyEvent] = field(default_factory=list)
    clips: int = 0  # clipped action dimensions
    fallbacks: int = 0
    safe_stops: int = 0
    stale: int = 0
    last_gripper: float = -1.0  # robosuite: -1 open
    # registered: "sign" executes the gripper command as -1 / +1 (OpenVLA-style); "hysteresis" as -1 / +1 too,
    # but it closes only above +gripper_threshold and opens only below -gripper_threshold (in between the
    # hand keeps its state): a generator whose samples waver around 0 at the grasp does not flutter the fingers
    gripper: str = "continuous"
    gripper_threshold: float = 0.5

    @classmethod
    def for_env(cls, env, fallback: str = "safe_stop", gripper: str = "continuous",
                gripper_threshold: float = 0.5) -> "SafetyLayer":
        inner = unwrap_env(env)
        low, high = inner.action_spec
        return cls(np.asarray(low, np.float64), np.asarray(high, np.float64), fallback, gripper=gripper,
                   gripper_threshold=gripper_threshold)

    def safe_stop(self, n: int) -> np.ndarray:
        """(n, 7): hold position and orientation, keep the last gripper command."""
        a = np.zeros((n, len(self.low)))
        a[:, -1] = self.last_gripper
        return a

    def filter(self, chunk: np.ndarray, step: int) -> np.ndarray:
        """(n, 7) chunk -> (n, 7) actions within bounds; clips and non-finite values are events."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if not np.isfinite(chunk).all():
            self.events.append(SafetyEvent(step, "nonfinite", "non-finite action: safe stop"))
            self.safe_stops += 1
            return self.safe_stop(len(chunk))
        out = np.clip(chunk, self.low, self.high)
        n = int((out != chunk).sum())
        if n:
            self.clips += n
            worst = float(np.abs(chunk - out).max())
            self.events.append(SafetyEvent(step, "clip", f"{n} dims clipped, worst excess {worst:.3f}"))
        if self.gripper == "sign":
            out[:, -1] = np.where(out[:, -1] >= 0.0, self.high[-1], self.low[-1])
        elif self.gripper == "hysteresis":
            closed = self.last_gripper >= 0.0  # the hand's state before this chunk
            for i, g in enumerate(out[:, -1]):
                closed = True if g > self.gripper_threshold else False if g < -self.gripper_threshold else closed
                out[i, -1] = self.high[-1] if closed else self.low[-1]
        return out

    def on_rejected(self, step: int, n: int, prior: np.ndarray | None) -> np.ndarray:
        """No chunk passed acceptance within the budget: the registered fallback, (n, 7)."""
        self.fallbacks += 1
        if self.fallback == "prior" and prior is not None:
            self.events.append(SafetyEvent(step, "fallback:prior", "candidate 0 of the first pass"))
            return self.filter(prior[:n], step)
        self.safe_stops += 1
        self.events.append(SafetyEvent(step, "fallback:safe_stop", "hold pose, keep gripper"))
        return self.safe_stop(n)

    def on_stale(self, step: int) -> None:
        self.stale += 1
        self.events.append(SafetyEvent(step, "stale", "rendered frames unchanged while the state moved"))

    def executed(self, action: np.ndarray) -> None:
        self.last_gripper = float(action[-1])


__all__ = ["SafetyEvent", "SafetyLayer"]
