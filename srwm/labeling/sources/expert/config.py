"""Every tuned constant of the scripted expert, in one dataclass a manifest can set.

`ExpertConfig.hash()` is the sha256 of its canonical JSON (sorted keys, repr floats): a
dataset build records it so that two builds with different experts are told apart.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from srwm.confio import config_hash

POS_SCALE = 0.05  # metres per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit action
OPEN, CLOSE = -1.0, 1.0
GRIPPER_MAX_OPENING = 0.08  # Panda finger span (m): what is wider cannot be grasped across


@dataclass
class ExpertConfig:
    # ---- servo (control.py)
    gain: float = 1.0  # action per unit (error / POS_SCALE)
    v_max: float = 0.75  # cap on |a[:3]|
    v_fine: float = 0.35  # cap near contact (descend / lower / push)
    slew: float = 0.25  # max change of each action component per step
    rot_gain: float = 1.0
    w_max: float = 0.6
    stall_steps: int = 15  # a move that makes no progress for this many steps gives up
    # ---- episode (planner.py)
    clearance: float = 0.07  # cruise height above everything between here and there
    grip_steps: int = 14
    release_steps: int = 10
    post_success_steps: int = 10
    max_attempts: int = 3
    max_steps: int = 1500
    settle_max_steps: int = 60  # wait for dropped objects to come to rest at most this long
    settle_speed: float = 0.02  # m/s: "at rest"
    order_leaves: bool = True  # order the leaves by their dependencies (False: BDDL order)
    max_redos: int = 2  # an earlier leaf a later step undid is redone at most this often
    # ---- grasp (skills/grasp.py)
    grasp_width_margin: float = 0.012  # grasped across when narrower than the opening less this
    grasp_depth: float = 0.03  # across the narrow side: fingers this far below the top
    tall_height: float = 0.12  # ... taller objects are held this far below the top:
    tall_grasp_depth: float = 0.05
    across_turn_deg: float = 45.0  # a narrow grasp may turn this far off the short side to clear a neighbour
    rim_inset: float = 0.012  # rim grasp: the pinch this far in from the outer edge
    rim_depth: float = 0.022  # ... and this far below the rim's top
    rim_floor_clear: float = 0.015  # ... but the hand this far over the floor inside at least (a shallow bowl)
    lift_after_grasp: float = 0.05
    # ---- lay down on a shelf (skills/lay_down.py)
    lay_min_tilt_deg: float = 30.0  # a site box tilted more than this off level is a shelf
    lay_tilt_deg: float = 30.0  # laying an object on a shelf: its held end this far above level
    lay_shift: float = 0.02  # ... and the object this far toward its base end from the region centre
    # ---- push (skills/push.py)
    push_max_height: float = 0.03  # flatter wide objects bound for a table zone are pushed (a 3.5 cm bowl is picked by its rim)
    push_grid: float = 0.015  # push route grid step (m)
    push_reapproach: int = 8  # come round behind the object at most this many times
    push_steps: int = 250  # control steps of one push leg at most
    # ---- fixtures (skills/drawer.py, hinge.py, knob.py)
    wide_range: float = 0.3  # a state's joint range wider than this: go past its near edge by
    range_inset: float = 0.35
    fixture_steps: int = 250  # control steps of one push / sweep at most
    open_tol: float = 0.03  # an implicit open is done within this of its goal joint value
    knob_raised: float = 0.3  # a knob's lever: its parts above this fraction of the knob's height
    sweep_stall_steps: int = 40  # a door / knob push that turns it less than 0.005 rad in this many steps gives up
    door_standoff: float = 0.12  # a door's handle is approached from this far in front
    door_pull_until: float = 0.6  # rad: a shut door is pulled by its handle this far open at least
    drag_min_open: float = 0.06  # m: a drawer out this far is dragged open from inside (not pulled by its handle)
    hook_max_height: float = 0.08  # m: a shut drawer's handle lower than this over the table is hooked, not pinched
    hook_tilt_deg: float = 45.0  # ... the closed fingers pointing down this far off vertical, toward the cabinet
    hook_behind: float = 0.004  # ... their tips this far behind the handle bar's back, in the gap to the front
    hook_depth: float = 0.002  # ... and this far below the bar's top
    hook_press: float = 0.02  # ... pulled with the target this far below the tips (they stay behind the bar)
    # ---- side entry into a region closed from above (skills/side_entry.py, side_geometry.py)
    side_tilts_deg: tuple[float, ...] = (45.0, 60.0, 30.0)  # trailing grasp: hand pitch off vertical, preferred first
    side_push_tilts_deg: tuple[float, ...] = (60.0, 75.0)  # pushing home: fingertips ahead, the hand well behind
    side_voxel: float = 0.005  # occupancy voxel and goal grid step (the container's own: half of it)
    side_min_room: float = 0.01  # the opening must be this much taller than the object
    side_entry_frac: float = 0.35  # entering, the object's bottom over the floor: this share of the room ...
    side_entry_min: float = 0.006  # ... at least
    side_entry_max: float = 0.02  # ... at most
    side_floor_gap: float = 0.004  # let go (and push) with the bottom this far over the floor
    side_inside_margin: float = 0.012  # goal origins this far inside the region box
    side_grasp_standoff: float = 0.07  # the pitched hand comes to the pinch along its axis from this far
    side_release_lead: float = 0.06  # let go at most this far short of the goal (the rest is pushed)
    side_stage_gap: float = 0.03  # the stage point: the object's leading side this far short of the front
    side_container_grow: float = 0.005  # clearance to the container's (and its shut door's) dense points
    side_scene_grow: float = 0.01  # ... to the rest of the scene
    side_grasp_grow: float = 0.008  # ... of the hand on its way down to the pinch
    side_way_grow: float = 0.012  # ... of object and hand on the carry to the stage point
    # ---- a standing slab laid flat into a shelf layer too low for it upright (skills/book.py)
    book_max_thickness: float = 0.045  # a slab: thinner than this, and at least twice as long and tall
    book_min_room: float = 0.015  # fits a layer when this much lower than its height (thickness lying)
    book_entry_gap: float = 0.02  # entering, its underside this far over the layer's floor
    book_stage_gap: float = 0.03  # the stage point: its leading end this far short of the front
    book_hand_margin: float = 0.005  # the fingertips stay this far short of the container's front

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "ExpertConfig":
        """From a manifest table; an unknown key is an error naming it."""
        d = dict(d or {})
        names = {f.name: f for f in fields(cls)}
        bad = sorted(set(d) - set(names))
        if bad:
            raise ValueError(f"unknown ExpertConfig key(s) {bad}; known: {sorted(names)}")
        out = {}
        for k, v in d.items():
            typ = str(names[k].type)
            if typ.startswith("tuple"):
                if (not isinstance(v, (list, tuple)) or not v
                        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
                    raise ValueError(f"ExpertConfig.{k} must be a non-empty list of numbers, got {v!r}")
                out[k] = tuple(float(x) for x in v)
                continue
            if typ == "bool":
                if not isinstance(v, bool):
                    raise ValueError(f"ExpertConfig.{k} must be true or false, got {v!r}")
                out[k] = v
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (typ == "int" and v != int(v)):
                raise ValueError(f"ExpertConfig.{k} must be {'an integer' if typ == 'int' else 'a number'}, got {v!r}")
            out[k] = int(v) if typ == "int" else float(v)
        return cls(**out)

    def hash(self) -> str:
        """sha256 (hex) of the canonical JSON: the expert's provenance."""
        return config_hash(self.to_dict(), compact=True)
