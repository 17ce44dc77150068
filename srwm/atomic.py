"""Files written whole or not at all: a temporary file beside the target, renamed over it.

A reader (a resumed build, `srwm-tables`, a second process) sees the old file or the complete
new one, never a part, and a write that fails or is killed leaves the target as it was.

    with atomic_path(out / "log.npz", suffix=".npz") as tmp:   # suffix: for writers that read it
        np.savez_compressed(tmp, **arrays)
    atomic_write_text(out / "ground_truth.json", json.dumps(obj))
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ""):
    """Yield a fresh temporary path in `path`'s folder (created if missing), ending in `suffix`
    (np.savez appends ".npz" to names without it, matplotlib reads the format from it); when the
    block ends it replaces `path`, when the block raises it is removed and `path` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes it 0600; the target gets an ordinary file's mode
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


__all__ = ["atomic_path", "atomic_write_text"]
