"""srwm-train: fit SR-WM or a baseline on built datasets (LeRobot layout checkpoints, acceptance, exact resume).

    srwm-train --config cpu --variant srwm --data /path/smoke --out runs/smoke [--max-minutes 2]
    srwm-train --train-config data_manifests/train/libero_object_cpu.toml --out runs/obj --resume
    accelerate launch --num_processes 2 -m srwm.cli.train ...     # DDP, SIGReg over the global batch

``--variant`` is a model variant (``srwm.model.factory.VARIANTS``) or a Table 4 switch
(``no_semantic_heads``, ``no_shuffled_negatives``, ``no_preservation``, ``no_phase``: SR-WM
trained without that loss). Command-line flags override the train config file.
Exit status: 0 finished or stopped by its time/step budget, 130 interrupted (a resumable
checkpoint was written), 1 a bad input or a non-finite loss.
"""

from __future__ import annotations

import argparse
import sys

from srwm.model.factory import VARIANTS
from srwm.model.losses import TABLE4_VARIANTS


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="srwm-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=("cpu", "paper"), default=None, help="model preset (default cpu)")
    switches = sorted(set(TABLE4_VARIANTS) - {"full"})
    p.add_argument("--variant", default=None, help=f"one of {sorted(VARIANTS)} or a Table 4 switch {switches}")
    p.add_argument("--data", nargs="+", default=None, help="built dataset directories (srwm-label build)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--train-config", default=None, help="TOML run file (data_manifests/train/*.toml)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None)
    p.add_argument("--no-counterfactual", action="store_true", help="executed negatives' outcomes do not supervise the heads")
    return p


def build_config(args):
    from srwm.train.config import TrainConfig, load_train_config

    over = {"model": args.config, "data": args.data, "max_minutes": args.max_minutes, "max_steps": args.max_steps,
            "batch_size": args.batch_size, "seed": args.seed, "device": args.device}
    if args.variant is not None:
        if args.variant in VARIANTS:
            over["variant"] = args.variant
        elif args.variant in TABLE4_VARIANTS:
            over["variant"], over["table4"] = "srwm", args.variant
        else:
            raise ValueError(f"--variant {args.variant!r}: not a model variant {sorted(VARIANTS)} "
                             f"nor a Table 4 switch {sorted(TABLE4_VARIANTS)}")
    if args.no_counterfactual:
        over["counterfactual"] = False
    if args.train_config:
        return load_train_config(args.train_config, **over)
    return TrainConfig.from_dict({k: v for k, v in over.items() if v is not None})


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = build_config(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"srwm-train: {e}", file=sys.stderr)
        return 1
    from srwm.datasets.windows import WindowError
    from srwm.records.checkpoint import CheckpointError
    from srwm.train.loop import NonFiniteLoss, train

    try:
        res = train(cfg, args.out, resume=args.resume)
    except (ValueError, FileNotFoundError, WindowError, CheckpointError, NonFiniteLoss) as e:
        print(f"srwm-train: {e}", file=sys.stderr)
        return 1
    print(f"{res.status} at step {res.step}")
    print(f"checkpoint: {res.last_checkpoint}")
    print(f"selected (validation, registered acceptance): "
          f"{'none eligible' if res.selected_step is None else f'step {res.selected_step}'}")
    if res.curves:
        print(f"curves: {res.curves}")
    print(f"logs: {res.run_dir / 'logs'}")
    return 130 if res.status == "interrupted" else 0


if __name__ == "__main__":
    sys.exit(main())
