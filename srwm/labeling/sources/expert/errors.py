"""The one exception the expert raises: a skill that failed or a leaf it cannot do."""

from __future__ import annotations

from contextlib import contextmanager


class LeafFailed(RuntimeError):
    """A goal leaf the expert could not achieve; the message is the reason."""


ExpertFailure = LeafFailed


@contextmanager
def one_failure_type(what: str):
    """Inside it, any other exception (a bug or an odd scene inside a skill) becomes ``LeafFailed`` naming
    ``what``, so the expert's callers see one failure type; ``LeafFailed`` itself passes unchanged."""
    try:
        yield
    except LeafFailed:
        raise
    except Exception as e:
        raise LeafFailed(f"{what} crashed: {type(e).__name__}: {e}") from e
