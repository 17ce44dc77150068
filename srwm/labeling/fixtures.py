"""Resolve which articulated joints each fixture leaf reads, from the fixture's asset XML.

This mirrors how LIBERO attaches joints to a site (`_load_sites_in_arena` in
`libero.envs.problems.*`): walk the fixture body's sub-bodies in document order; a
site found in a sub-body takes that sub-body's own joints, the last match winning;
the walk stops at the first sub-body with no sites. A fixture named directly (not
through one of its sites) reads all of the fixture's joints. Needs LIBERO's object
classes (asset XML only), no simulator.
"""

from __future__ import annotations

import dataclasses

from srwm.labeling.taskspec import TaskSpec


def _site_joints(fixture_obj, site_name: str) -> tuple[str, ...] | None:
    found = None
    for part in fixture_obj.worldbody.find("body").findall(".//body"):
        sites = part.findall(".//site")
        if not sites:
            break
        if any(s.get("name") == site_name for s in sites):
            found = tuple(j.get("name") for j in part.findall("./joint"))
    return found


def resolve_fixture_joints(spec: TaskSpec) -> TaskSpec:
    """Return `spec` with `FixtureRef.joints` filled for every fixture leaf."""
    from libero.libero.envs.objects import get_object_fn  # heavy import: robosuite

    cache: dict[str, object] = {}
    leaves = []
    for leaf in spec.goal_leaves:
        ref = leaf.fixture
        if ref is not None:
            if ref.body not in cache:
                cache[ref.body] = get_object_fn(ref.category)(name=ref.body)
            obj = cache[ref.body]
            if ref.entity == ref.body:
                joints = tuple(obj.joints)
            else:
                joints = _site_joints(obj, ref.entity)
                if joints is None:
                    raise ValueError(
                        f"{spec.bddl_path}:{leaf.line}: fixture site {ref.entity!r} not found "
                        f"in the asset of {ref.body!r} ({ref.category})"
                    )
            leaf = dataclasses.replace(leaf, fixture=dataclasses.replace(ref, joints=joints))
        leaves.append(leaf)
    return dataclasses.replace(spec, goal_leaves=tuple(leaves), fixture_joints_resolved=True)
