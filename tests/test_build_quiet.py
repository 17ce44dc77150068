"""A build prints no FFmpeg muxer lines: LeRobot's video concatenation under `build_write.quiet_libav`."""

import subprocess
import sys

SCRIPT = """
import sys
from pathlib import Path
import av, numpy as np
from lerobot.datasets.video_utils import concatenate_video_files
if sys.argv[2] == "quiet":
    from srwm.datasets.build_write import quiet_libav
    quiet_libav()
out = Path(sys.argv[1])
paths = []
for k in range(2):
    p = out / f"v{k}.mp4"
    with av.open(str(p), "w") as c:
        s = c.add_stream("mpeg4", rate=10)
        s.width = s.height = 16
        s.pix_fmt = "yuv420p"
        for i in range(5):
            c.mux(s.encode(av.VideoFrame.from_ndarray(np.full((16, 16, 3), 40 * i, np.uint8), format="rgb24")))
        c.mux(s.encode())
    av.logging.restore_default_callback()  # as LeRobot's encoder does after every episode
    paths.append(p)
concatenate_video_files(paths, out / "all.mp4")
print("ok", (out / "all.mp4").stat().st_size > 0)
"""


def _run(tmp_path, mode):
    d = tmp_path / mode
    d.mkdir()
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(d), mode], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "ok True" in r.stdout, r.stderr[-2000:]
    return r.stderr


def test_video_concatenation_prints_no_muxer_lines(tmp_path):
    assert "Starting second pass" in _run(tmp_path, "loud")  # what a build printed between its bars
    assert "[mp4 @" not in _run(tmp_path, "quiet")
