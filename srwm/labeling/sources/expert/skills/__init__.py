"""One module per skill; each skill is a generator of actions taking the `Expert` (`ex`):

    pick_place  relation leaves: push / side entry / pick (grasp.py) + place (place.py,
                lay_down.py)
    fixture     open / close / turnon / turnoff: drawer.py (slide), hinge.py (door), knob.py
"""
