"""Small hand-written BDDL problems and signal sequences for the pure-logic tests."""

import numpy as np

from srwm.labeling.bddl import parse_bddl
from srwm.labeling.events import EpisodeSignals

PICK_PLACE_AND_DRAWER = """
(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language open the top drawer and put the bowl inside)
  (:regions
    (bowl_init_region (:target kitchen_table) (:ranges ((-0.1 -0.1 0.0 0.0))))
    (top_region (:target wooden_cabinet_1))
  )
  (:fixtures kitchen_table - kitchen_table wooden_cabinet_1 - wooden_cabinet)
  (:objects akita_black_bowl_1 - akita_black_bowl plate_1 - plate)
  (:obj_of_interest akita_black_bowl_1 wooden_cabinet_1_top_region)
  (:init (On akita_black_bowl_1 kitchen_table_bowl_init_region))
  (:goal (And (Open wooden_cabinet_1_top_region) (In akita_black_bowl_1 wooden_cabinet_1_top_region)))
)
"""

ON_PLATE = """
(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language put the bowl on the plate)
  (:fixtures kitchen_table - kitchen_table)
  (:objects akita_black_bowl_1 - akita_black_bowl plate_1 - plate)
  (:goal (And (On akita_black_bowl_1 plate_1)))
)
"""


def spec_of(text: str, name: str = "synthetic.bddl"):
    return parse_bddl(f"/synthetic/{name}", text=text)


def pick_place_signals(T: int = 40, grasp_at: int = 8, lift_at: int = 14, near_at: int = 24,
                       place_at: int = 28, release_at: int = 31) -> EpisodeSignals:
    """One-leaf pick-and-place: approach, two-pad grasp, lift and carry, place, release."""
    L = 1
    eef = np.zeros((T, 3))
    tgt = np.zeros((T, L, 3))
    goal = np.tile(np.array([0.3, 0.0, 0.0]), (T, L, 1))
    contact = np.zeros((T, L), bool)
    for t in range(T):
        if t < grasp_at:
            eef[t] = [0.0, 0.0, 0.2 - 0.02 * t]
            tgt[t, 0] = [0.0, 0.0, 0.0]
        elif t < release_at:
            s = max(0, t - lift_at)
            x = min(0.3, 0.3 * s / max(1, near_at - lift_at + 2))
            z = 0.05 if lift_at <= t < place_at else 0.0
            tgt[t, 0] = [x, 0.0, z]
            eef[t] = tgt[t, 0] + [0.0, 0.0, 0.01]
            contact[t, 0] = True
        else:
            tgt[t, 0] = [0.3, 0.0, 0.0]
            eef[t] = [0.3, 0.0, 0.05 + 0.02 * (t - release_at)]
    sat = np.zeros((T, L), bool)
    sat[place_at:, 0] = True
    return EpisodeSignals(
        contact=contact, contact_valid=np.ones((T, L), bool), pad_left=contact.copy(),
        pad_right=contact.copy(), satisfied=sat, target_pos=tgt, goal_pos=goal,
        fixture_joint=np.full((T, L), np.nan), fixture_state=np.full((T, L), -2, np.int8), eef_pos=eef,
    )
