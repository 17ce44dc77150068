"""One module per skill; each skill is a generator of actions taking the `Expert` (`ex`):

    pick_place    a relation leaf: push, side entry, or pick + place
    grasp         top-down grasps (across, a narrow section, a rim), slide out from under
    place         top-down place on / in a region; lay_down: onto an inclined shelf
    push          slide a flat wide object over the table into a zone
    side_entry    in sideways into a region closed from above (side_geometry: its geometry)
    fixture       a fixture leaf: drawer (slide), hinge (door: sweep, pull a shut one open), knob
"""
