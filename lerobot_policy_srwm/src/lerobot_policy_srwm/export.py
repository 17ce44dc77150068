"""``srwm-lerobot-export PRETRAINED_MODEL...``: write LeRobot's processor files beside an srwm checkpoint.

``lerobot-eval --policy.path=DIR`` loads ``DIR/policy_preprocessor.json`` and ``policy_postprocessor.json``
(with their normaliser state). ``SrwmPolicy.from_pretrained`` writes them on first use when missing;
this command does it ahead of time (e.g. before committing a checkpoint, or for a folder the
evaluation will not be allowed to write). Nothing else in the folder changes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="srwm-lerobot-export",
                                 description="Write LeRobot's processor files beside srwm checkpoints (pretrained_model folders).")
    ap.add_argument("paths", nargs="+", help="pretrained_model folders (config.json + model.safetensors)")
    args = ap.parse_args(argv)
    from .processor_srwm import write_processors

    for p in args.paths:
        if not (Path(p) / "config.json").is_file():
            print(f"srwm-lerobot-export: {p}: no config.json", file=sys.stderr)
            return 2
        for f in write_processors(p):
            print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
