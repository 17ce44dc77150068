"""Knobs (a stove's burner switch): turned on or off by pushing the knob's lever sideways
about its hinge (`hinge.sweep`)."""

from __future__ import annotations

from srwm.labeling.sources.expert.skills import hinge


def turn(ex, st, jname, qg, sgn):
    yield from hinge.sweep(ex, st, jname, qg, sgn)
