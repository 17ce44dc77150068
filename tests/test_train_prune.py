"""Which checkpoints a run keeps (`train.loop._prune`): the last few, the selected one, and the first at or past
each multiple of `keep_every`, wherever the epochs' validations fall."""

from types import SimpleNamespace

from srwm.records import checkpoint as ck
from srwm.train.loop import _prune


def _run(tmp_path, steps):
    for s in steps:
        ck.step_dir(tmp_path, s).mkdir(parents=True)
    return tmp_path


def _kept(run):
    return sorted(int(p.name) for p in (run / ck.CHECKPOINTS).iterdir() if p.name.isdigit())


def test_keep_every_keeps_the_first_checkpoint_past_each_multiple(tmp_path):
    steps = [619 * k for k in range(1, 13)] + [8000]  # a 619-step epoch: no validation on a multiple of 2,000
    run = _run(tmp_path, steps)
    _prune(run, 2, SimpleNamespace(selected=lambda: SimpleNamespace(step=1238)), keep_every=2000)
    assert _kept(run) == [1238, 2476, 4333, 6190, 7428, 8000]  # selected, first past 2k/4k/6k, last two


def test_keep_every_on_the_multiples_and_off(tmp_path):
    run = _run(tmp_path / "a", [1, 2, 3, 4, 5, 6])
    _prune(run, 1, SimpleNamespace(selected=lambda: None), keep_every=2)
    assert _kept(run) == [2, 4, 6]
    run = _run(tmp_path / "b", [1, 2, 3, 4, 5, 6])
    _prune(run, 2, SimpleNamespace(selected=lambda: None))
    assert _kept(run) == [5, 6]
