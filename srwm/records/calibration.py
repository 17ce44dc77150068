"""The calibration file `srwm-eval calibrate` writes and the repair rules read: eta, the call budget and the
best fixed stream per generator, chosen on validation rollouts from sampled placements (never test inits).

Read by the evaluator (``eval.protocol.load_calibration``, which adds the run's own checks) and by the
`policy_rollout` build source (``datasets.manifest``), so the file's format and what makes it admissible
live here, below both."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from srwm.atomic import atomic_write_text


class CalibrationError(ValueError):
    """A calibration file that cannot be read or may not calibrate anything (names the file)."""


@dataclass(frozen=True)
class GeneratorCalibration:
    best_fixed_id: int
    eta: float
    max_generation_calls: int  # per replan, every FM chunk counted (first-pass K included)
    checkpoint_sha256: str
    validation_success: tuple[float, ...] = ()  # per fixed stream k, on the validation placements
    #: fraction of the selector's validation replans whose chosen chunk passes acceptance under this eta
    #: (score >= eta and no predicted violation): the repair rules resample at the other replans, and fall
    #: back where the budget finds no passing chunk. None in calibrations made before it
    validation_acceptance: float | None = None
    validation_no_violation: float | None = None  # ... of those replans with no predicted violation


@dataclass(frozen=True)
class Calibration:
    """Values chosen on validation episodes started from sampled placements (never test inits)."""

    run: str
    split: str  # must be "val"
    placement: str  # must be "sampled"
    suite: str
    tasks: tuple[int, ...]
    placement_seeds: tuple[int, ...]
    min_distance_to_official: float  # smallest state distance of a placement to any official init
    generators: dict[str, GeneratorCalibration]
    K: int
    path: str = ""


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration JSON -> Calibration; CalibrationError naming the file for a missing or malformed
    one, or one not made on sampled validation placements away from every official init state."""
    file = str(path)
    try:
        d = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{file}: calibration file not found (make it with `srwm-eval calibrate RUN.toml`)") \
            from None
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{file}: not valid JSON: {e}") from None
    try:
        gens = {k: GeneratorCalibration(**{**v, "validation_success": tuple(v.get("validation_success", ()))})
                for k, v in d.pop("generators").items()}
        cal = Calibration(**{**d, "tasks": tuple(d["tasks"]), "placement_seeds": tuple(d["placement_seeds"]),
                             "generators": gens, "path": file})
    except (KeyError, TypeError, AttributeError) as e:
        raise CalibrationError(f"{file}: malformed calibration: {e}") from None
    if cal.split != "val" or cal.placement != "sampled":
        raise CalibrationError(f"{file}: calibration was made on split={cal.split!r} placement={cal.placement!r}; "
                               "only validation episodes from sampled placements may calibrate")
    if not cal.min_distance_to_official > 1e-6:
        raise CalibrationError(f"{file}: a calibration placement coincides with an official (test) init state")
    return cal


def write_calibration(cal: Calibration, path: str | Path) -> None:
    d = dataclasses.asdict(cal)
    d.pop("path")
    atomic_write_text(path, json.dumps(d, indent=1, sort_keys=True))


__all__ = ["Calibration", "CalibrationError", "GeneratorCalibration", "read_calibration", "write_calibration"]
