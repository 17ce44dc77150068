"""The one exception the expert raises: a skill that failed or a leaf it cannot do."""

from __future__ import annotations


class LeafFailed(RuntimeError):
    """A goal leaf the expert could not achieve; the message is the reason."""


ExpertFailure = LeafFailed
