"""`--video`: an MP4 of a rollout, re-rendered afterwards from its stored simulator states.

Rendering after the rollout keeps the closed loop's timing and its observations
untouched (the model only ever sees the frames it asked for). Both cameras side by
side, 10 fps (every second 20 Hz control step), in the dataset's orientation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from srwm.atomic import atomic_path
from srwm.labeling.sim.env import set_state


def write_video(path: Path, te, states: np.ndarray, stride: int = 2, fps: int = 10) -> Path:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    r = te.observer.renderer
    frames = []
    for s in states[::stride]:
        set_state(te.env, s)
        frames.append(np.concatenate([r.render(c) for c in r.cameras], axis=1))
    h, w = frames[0].shape[:2]
    with atomic_path(path, suffix=".mp4") as tmp:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        vw.release()
    return path


__all__ = ["write_video"]
