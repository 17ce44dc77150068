"""A training window's 20 Hz chunk, executed from its anchor's stored state, lands on the stored
state at the chunk's end (the window's last boundary): the chunk, the anchor and the time base
agree with the simulator, not only with the table."""

import numpy as np
import pytest

from srwm.datasets.windows import TrainingWindows, WindowConfig
from srwm.model.config import cpu_config

pytestmark = pytest.mark.sim


def test_a_windows_chunk_replays_to_its_last_boundary(smoke_dataset, tmp_path):
    import pyarrow.parquet as pq

    from srwm.labeling.sim.scene import REPLAY_TOL, load_episode_scene, make_scene_env, restore_frame

    w = TrainingWindows(smoke_dataset, WindowConfig.from_model_config(cpu_config(), cache_dir=str(tmp_path), progress=False))
    t = pq.read_table(next((smoke_dataset / "data").rglob("*.parquet"))).to_pydict()
    sim, n = np.asarray(t["observation.sim_state"]), np.asarray(t["observation.sim_state_len"]).ravel()
    scene = load_episode_scene(smoke_dataset, 0)
    env = make_scene_env(smoke_dataset, scene)
    nq = env.env.sim.model.nq
    errs = []
    try:
        for i in np.linspace(0, len(w) - 1, 4).round().astype(int):
            it = w[int(i)]
            f = it["meta"]["frame_index"]
            end = f + w.cfg.chunk_len // 2  # H control steps = H / stride frames on
            restore_frame(env, scene, f, state=sim[f][:n[f]], apply=False)
            for a in it["inputs"]["actions"].numpy():
                env.step(a.astype(np.float64))
            q = env.env.sim.get_state().flatten()[1:1 + nq]
            errs.append(np.abs(q - sim[end][:n[end]][1:1 + nq]).max())
            # the window's last future state is that stored frame's proprioception
            np.testing.assert_array_equal(it["inputs"]["future_state"][-1].numpy(), np.asarray(t["observation.state"][end], np.float32))
    finally:
        env.close()
    assert max(errs) <= REPLAY_TOL, errs
