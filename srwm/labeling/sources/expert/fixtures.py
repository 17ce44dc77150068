"""Articulated fixtures as the expert reads them: which joint of which fixture opens a
region, and what joint value LIBERO reads as open / closed / on / off."""

from __future__ import annotations

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.errors import LeafFailed


class Fixtures:
    """Mixin of the `Expert`: needs `sim`, `inner`, `cfg`."""

    def movable_joints(self, joints) -> list[str]:
        import mujoco

        model, _ = geo.raw(self.sim)
        out = []
        for j in joints or ():
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            if jid >= 0 and int(model.jnt_type[jid]) in (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)):
                out.append(j)
        return out

    def entity_joints(self, entity: str) -> list[str]:
        return self.movable_joints(getattr(self.inner.get_object(entity), "joints", ()))

    def articulated_entity(self, entity: str) -> str | None:
        """The entity whose joints gate access to `entity` (a fixture site): the site itself
        when LIBERO attaches joints to it (a drawer), else its parent fixture when that is
        articulated (a microwave's heating region behind the door), else None (a caddy)."""
        if self.entity_joints(entity):
            return entity
        site = self.inner.object_sites_dict.get(entity)
        parent = getattr(site, "parent_name", None)
        if parent and parent in self.inner.object_states_dict and self.entity_joints(parent):
            return parent
        return None

    def articulation(self, entity: str, joints: tuple[str, ...] = ()):
        """(joint name, fixture object) of the articulated part an entity (fixture or site) reads."""
        cands = self.movable_joints(joints) if joints else self.entity_joints(entity)
        if not cands:
            raise LeafFailed(f"no articulated joint for {entity} (joints {tuple(joints)})")
        site = self.inner.object_sites_dict.get(entity)
        parent = site.parent_name if site is not None else entity
        return cands[0], self.inner.get_object(parent)

    def q_goal(self, fixture_obj, state: str, q: float) -> float:
        """Joint value to drive to so that LIBERO reads `state` ('open'|'closed'|'on'|'off')."""
        art = fixture_obj.object_properties["articulation"]
        key = {"open": "default_open_ranges", "closed": "default_close_ranges",
               "on": "default_turnon_ranges", "off": "default_turnoff_ranges"}[state]
        lo, hi = min(art[key]), max(art[key])
        if hi - lo > self.cfg.wide_range:  # wide range: go a safe distance past its near edge
            d = self.cfg.range_inset
            return lo + d if q < lo else hi - d if q > hi else q
        return 0.5 * (lo + hi)

    def fixture_step(self, st):
        joints = st.leaf.fixture.joints if (st.leaf is not None and st.leaf.fixture is not None) else ()
        jname, fobj = self.articulation(st.target, joints)
        state = {"open": "open", "close": "closed", "turnon": "on", "turnoff": "off"}[st.kind]
        return jname, fobj, state

