"""The expert's one failure type: inside ``one_failure_type`` any exception becomes ``LeafFailed`` naming what
crashed, ``LeafFailed`` passes unchanged, and a plan generator wrapped in it still closes cleanly."""

import pytest

from srwm.labeling.sources.expert.errors import LeafFailed, one_failure_type


def plan(exc=None):
    with one_failure_type("pick_place(bowl)"):
        yield 1
        if exc is not None:
            raise exc
        yield 2


def test_other_exceptions_become_leaf_failed_naming_the_step():
    g = plan(KeyError("site"))
    next(g)
    with pytest.raises(LeafFailed, match=r"^pick_place\(bowl\) crashed: KeyError: 'site'$") as e:
        next(g)
    assert isinstance(e.value.__cause__, KeyError)


def test_leaf_failed_passes_unchanged_and_close_is_not_a_failure():
    g = plan(LeafFailed("grasp missed"))
    next(g)
    with pytest.raises(LeafFailed, match="^grasp missed$") as e:
        next(g)
    assert e.value.__cause__ is None
    g = plan()
    assert next(g) == 1
    g.close()  # GeneratorExit is not an Exception: no LeafFailed on an abandoned plan
    assert list(plan()) == [1, 2]
