"""Per-frame semantic signals read from LIBERO simulator state.

`SignalReader(env, spec)` binds a TaskSpec to a live LIBERO env once (geom ids,
joint addresses, predicate callables), then `read()` turns the current MuJoCo
state into a `FrameSignals` record: plain numpy values, no simulator objects.

- contact: any MuJoCo contact between a gripper collision geom and a geom of the
  leaf's target body subtree (by geom id; a fixture leaf's target is the part its
  articulated joint moves, so touching the cabinet frame is not touching the drawer); contacts deeper than `max_penetration`
  are flagged invalid and masked.
- finger pads: left/right pad contact with the target, the raw input of stable grasp
  (the temporal window lives in `labeling.events.stable_grasp`, pure numpy); `object_pads`:
  both pads on each of the task's objects (`SignalReader.objects`: the BDDL objects, not the
  fixtures), a leaf's target or not, so a grasp of a distractor is seen too.
- predicate: LIBERO's own predicate functions on `env.object_states_dict`, exactly
  what `env._eval_predicate` calls, so truth agrees with `_check_success` per frame.
- fixture: the articulated joint(s) the leaf reads (TaskSpec FixtureRef), their
  qpos, and the discrete state by LIBERO's own thresholds (`is_open`/`is_close`,
  `turn_on`/`turn_off` of the fixture class).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from srwm.labeling.taskspec import TaskSpec

# MuJoCo joint types that carry an articulation value (mjJNT_SLIDE, mjJNT_HINGE).
_ARTICULATED = (2, 3)

FIXTURE_UNKNOWN = -1  # between LIBERO's two thresholds: neither state holds
# A resting drawer / door / knob sits exactly at its native rest value, where LIBERO's strict
# "closed" / "off" tests (e.g. SlideCabinet: qpos < 0.0) fail. fixture_state reads closed / off
# there too when the joint lies within this distance (m or rad) of the native close / off
# range (`default_close_ranges` / `default_turnoff_ranges`, themselves 0.005 wide), and the
# frame is flagged (`fixture_rest`); the predicate label keeps LIBERO's strict test.
FIXTURE_REST_TOL = 0.005


@dataclass
class FrameSignals:
    """Signals of one frame; L = number of goal leaves.

    contact, contact_valid, pad_left, pad_right, satisfied, predicate: (L,) bool
    predicate_mask: (L,) bool, False for leaves LIBERO cannot evaluate (unsupported)
    target_pos: (L, 3) float64 world position of each leaf's target body (for a fixture
                leaf: the part its joint moves, e.g. the drawer, the door, the knob)
    goal_pos:   (L, 3) float64 position of the goal entity (nan for fixture leaves)
    fixture_joint: (L,) float64 qpos of the leaf's articulated joint (nan if none)
    fixture_state: (L,) int8  1 = desired-side state holds (open / on), 0 = the
                   other (closed / off), -1 = neither (masked); -2 = not a fixture leaf
    eef_pos: (3,), gripper_qpos: (2,), success: bool (native `_check_success`)
    object_pads: (O,) bool, O = len(SignalReader.objects): both finger pads touch object o,
                 every such contact within `max_penetration` (a valid contact)
    """

    contact: np.ndarray
    contact_valid: np.ndarray
    pad_left: np.ndarray
    pad_right: np.ndarray
    predicate: np.ndarray
    satisfied: np.ndarray
    predicate_mask: np.ndarray
    target_pos: np.ndarray
    goal_pos: np.ndarray
    fixture_joint: np.ndarray
    fixture_state: np.ndarray
    eef_pos: np.ndarray
    gripper_qpos: np.ndarray
    success: bool
    fixture_rest: np.ndarray | None = None  # (L,) bool: closed / off only by FIXTURE_REST_TOL
    object_pads: np.ndarray | None = None  # (O,) bool: both pads on each of `SignalReader.objects`


def _body_subtree_geoms(model, root_body: int) -> np.ndarray:
    """Geom ids of every body in the subtree rooted at `root_body`."""
    parent = np.asarray(model.body_parentid)
    in_tree = np.zeros(model.nbody, dtype=bool)
    in_tree[root_body] = True
    for b in range(root_body + 1, model.nbody):  # MuJoCo orders bodies parent-first
        if in_tree[parent[b]]:
            in_tree[b] = True
    return np.flatnonzero(in_tree[np.asarray(model.geom_bodyid)])


class SignalReader:
    """Reads FrameSignals for `spec` from the LIBERO env `env` (OffScreenRenderEnv or its inner env)."""

    def __init__(self, env, spec: TaskSpec, max_penetration: float = 0.02):
        self.env = getattr(env, "env", env)  # OffScreenRenderEnv wraps the problem env
        self.spec = spec
        self.max_penetration = max_penetration
        self.bind()

    def bind(self) -> None:
        """(Re)bind ids; call again after `env.reset()` rebuilt the model."""
        env, spec = self.env, self.spec
        m = env.sim.model._model
        self._m, self._d = m, env.sim.data._data
        L = spec.n_leaves
        gripper = env.robots[0].gripper.important_geoms
        gid = lambda names: np.array([m.geom(n).id for n in names], dtype=np.int64)
        self._grip = np.zeros(m.ngeom, dtype=bool)
        hand = [g for g in env.robots[0].gripper.contact_geoms]
        self._grip[gid(hand)] = True
        self._pad_l = np.zeros(m.ngeom, dtype=bool)
        self._pad_l[gid(gripper["left_fingerpad"])] = True
        self._pad_r = np.zeros(m.ngeom, dtype=bool)
        self._pad_r[gid(gripper["right_fingerpad"])] = True

        self._target_body = np.zeros(L, dtype=np.int64)
        self._target_geoms = []
        self._goal_kind, self._goal_ref = [], []
        self._fix_qadr = np.full(L, -1, dtype=np.int64)
        self._fix_obj, self._fix_jadr = [], []
        self._predicates = []
        from libero.libero.envs.predicates import get_predicate_fn

        states = env.object_states_dict
        for i, leaf in enumerate(spec.goal_leaves):
            jadr, part_body = [], None
            if leaf.fixture is not None:
                arts = [m.joint(j) for j in leaf.fixture.joints
                        if _has_joint(m, j) and m.joint(j).type[0] in _ARTICULATED]
                if not arts:
                    raise ValueError(f"{spec.bddl_path}:{leaf.line}: no articulated joint among "
                                     f"{leaf.fixture.joints} in the simulator model")
                jadr = [j.qposadr[0] for j in arts]
                self._fix_qadr[i] = jadr[0]
                # the fixture part acted on: the body the joint moves (drawer, door, knob)
                part_body = int(arts[0].bodyid[0])
                self._fix_obj.append(env.get_object(leaf.fixture.body))
            else:
                self._fix_obj.append(None)
            self._fix_jadr.append(jadr)

            mask = np.zeros(m.ngeom, dtype=bool)
            b = part_body if part_body is not None else env.obj_body_id.get(leaf.target)
            if b is None:  # an unsupported leaf may name a region: no body, no contact
                if leaf.supported:
                    raise ValueError(f"{spec.bddl_path}:{leaf.line}: {leaf.target!r} is not a simulator body")
                b = 0
            else:
                mask[_body_subtree_geoms(m, b)] = True
            self._target_body[i] = b
            self._target_geoms.append(mask)

            if leaf.supported:
                fn = get_predicate_fn(leaf.predicate)
                self._predicates.append((fn, tuple(states[a] for a in leaf.args)))
            else:
                self._predicates.append((lambda *a: False, ()))
            if leaf.kind == "relation":
                g = leaf.goal
                if g in env.obj_body_id:
                    self._goal_kind.append("body"); self._goal_ref.append(env.obj_body_id[g])
                else:
                    self._goal_kind.append("site"); self._goal_ref.append(m.site(g).id)
            else:
                self._goal_kind.append(None); self._goal_ref.append(None)
        self._leaves = spec.goal_leaves
        # every object of the task (not the fixtures), a leaf's target or a distractor
        self.objects = tuple(o for o in spec.objects if o in env.obj_body_id)
        self._object_geoms = np.zeros((len(self.objects), m.ngeom), dtype=bool)
        for k, o in enumerate(self.objects):
            self._object_geoms[k, _body_subtree_geoms(m, env.obj_body_id[o])] = True
        self._pred_mask = np.array([lf.supported for lf in spec.goal_leaves], dtype=bool)

    def _contacts(self, L: int):
        """-> contact, valid, pad_l, pad_r (L,) per leaf target, object_pads (O,) per task object."""
        d = self._d
        n = d.ncon
        contact = np.zeros(L, dtype=bool)
        valid = np.ones(L, dtype=bool)
        pad_l = np.zeros(L, dtype=bool)
        pad_r = np.zeros(L, dtype=bool)
        obj_pads = np.zeros(len(self.objects), dtype=bool)
        if n == 0:
            return contact, valid, pad_l, pad_r, obj_pads
        geom = d.contact.geom[:n]
        dist = d.contact.dist[:n]
        g1, g2 = geom[:, 0], geom[:, 1]
        grip1, grip2 = self._grip[g1], self._grip[g2]
        sel = grip1 | grip2
        if not sel.any():
            return contact, valid, pad_l, pad_r, obj_pads
        g1, g2, grip1, dist = g1[sel], g2[sel], grip1[sel], dist[sel]
        other = np.where(grip1, g2, g1)
        mine = np.where(grip1, g1, g2)
        for i, tmask in enumerate(self._target_geoms):
            hit = tmask[other]
            if hit.any():
                contact[i] = True
                valid[i] = bool((dist[hit] > -self.max_penetration).all())
                pad_l[i] = bool(self._pad_l[mine[hit]].any())
                pad_r[i] = bool(self._pad_r[mine[hit]].any())
        for k, omask in enumerate(self._object_geoms):
            hit = omask[other]
            if hit.any():
                obj_pads[k] = bool(self._pad_l[mine[hit]].any() and self._pad_r[mine[hit]].any()
                                   and (dist[hit] > -self.max_penetration).all())
        return contact, valid, pad_l, pad_r, obj_pads

    def read(self) -> FrameSignals:
        d = self._d
        L = len(self._leaves)
        contact, valid, pad_l, pad_r, obj_pads = self._contacts(L)
        pred = np.array([bool(fn(*args)) for fn, args in self._predicates], dtype=bool)
        desired = np.array([lf.desired for lf in self._leaves], dtype=bool)
        xpos = d.xpos
        target_pos = xpos[self._target_body].copy()
        goal_pos = np.full((L, 3), np.nan)
        fix_joint = np.full(L, np.nan)
        fix_state = np.full(L, -2, dtype=np.int8)
        fix_rest = np.zeros(L, dtype=bool)
        qpos = d.qpos
        for i, leaf in enumerate(self._leaves):
            k = self._goal_kind[i]
            if k == "body":
                goal_pos[i] = xpos[self._goal_ref[i]]
            elif k == "site":
                goal_pos[i] = d.site_xpos[self._goal_ref[i]]
            if self._fix_qadr[i] >= 0:
                fix_joint[i] = qpos[self._fix_qadr[i]]
                fix_state[i] = self._fixture_state(i, leaf.predicate, qpos)
                if fix_state[i] == FIXTURE_UNKNOWN and self._at_rest(i, leaf.predicate, qpos):
                    fix_state[i], fix_rest[i] = 0, True
        return FrameSignals(
            contact=contact, contact_valid=valid, pad_left=pad_l, pad_right=pad_r,
            predicate=pred, satisfied=pred == desired, predicate_mask=self._pred_mask.copy(), target_pos=target_pos, goal_pos=goal_pos,
            fixture_joint=fix_joint, fixture_state=fix_state,
            eef_pos=d.site_xpos[self.env.robots[0].eef_site_id].copy(),
            gripper_qpos=qpos[self.env.robots[0]._ref_gripper_joint_pos_indexes].copy(),
            success=bool(self._pred_mask.all()) and self.spec.goal.evaluate(list(pred == desired)),
            fixture_rest=fix_rest, object_pads=obj_pads,
        )

    def _at_rest(self, i: int, predicate: str, qpos) -> bool:
        """Every joint of the leaf within FIXTURE_REST_TOL of the native close / off range."""
        art = self._fix_obj[i].object_properties.get("articulation", {})
        rng = art.get("default_close_ranges" if predicate in ("open", "close") else "default_turnoff_ranges")
        if not rng:
            return False
        lo, hi = min(rng), max(rng)
        return all(max(lo - qpos[a], 0.0, qpos[a] - hi) <= FIXTURE_REST_TOL for a in self._fix_jadr[i])

    def _fixture_state(self, i: int, predicate: str, qpos) -> int:
        """LIBERO's own thresholds, aggregated over joints as its ObjectState does."""
        obj, adrs = self._fix_obj[i], self._fix_jadr[i]
        vals = [qpos[a] for a in adrs]
        if predicate in ("open", "close"):
            is_open = any(obj.is_open(v) for v in vals)
            is_closed = all(obj.is_close(v) for v in vals)
        else:
            # turn_on/turn_off also recolour the burner site, exactly as the native predicate does
            is_open = any(obj.turn_on(v) for v in vals)
            is_closed = all(obj.turn_off(v) for v in vals)
        if is_open and not is_closed:
            return 1
        if is_closed and not is_open:
            return 0
        return FIXTURE_UNKNOWN


def _has_joint(model, name: str) -> bool:
    try:
        model.joint(name)
        return True
    except KeyError:
        return False
