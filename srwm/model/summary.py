"""Parameter counts per module for SR-WM and every baseline, next to the paper's Table 7.

    python -m srwm.model.summary --config paper
    python -m srwm.model.summary --config cpu --variant srwm --variant lewm_fm
"""

from __future__ import annotations

import argparse
from types import MappingProxyType

import torch

from .config import get_config
from .factory import VARIANTS, build_model

#: Table 7 (efficiency table) totals in millions; all rows report trainable == total.
TABLE7_M = MappingProxyType(
    {
        "lewm_backbone": 15.0,
        "lewm_fm": 35.8,
        "instance_slots_fm": 39.1,
        "srwm_world_only": 24.6,
        "srwm": 45.4,
    }
)


def count(module: torch.nn.Module) -> tuple[int, int]:
    """(total, trainable) parameter counts."""
    total = sum(p.numel() for p in module.parameters())
    return total, sum(p.numel() for p in module.parameters() if p.requires_grad)


def module_counts(model: torch.nn.Module) -> dict[str, int]:
    """Top-level modules, with the backbone split into its parts."""
    out: dict[str, int] = {}
    for name, child in model.named_children():
        if name == "backbone":
            for sub, c in child.named_children():
                out[f"backbone.{sub}"] = count(c)[0]
        else:
            n = count(child)[0]
            if n:
                out[name] = n
    own = sum(p.numel() for p in model.parameters(recurse=False))
    if own:
        out["(own parameters)"] = own
    return out


def _m(n: int) -> str:
    return f"{n / 1e6:8.3f}M"


def summarize(config_name: str, variants=None) -> str:
    torch.manual_seed(0)
    cfg = get_config(config_name)
    lines = [f"# srwm model summary: config {config_name!r}"]
    rows = []
    for v in variants or list(VARIANTS):
        model = build_model(cfg, v)
        total, trainable = count(model)
        lines.append(f"\n## {v}: {VARIANTS[v]}")
        for name, n in module_counts(model).items():
            lines.append(f"  {name:<28s}{_m(n)}")
        lines.append(f"  {'TOTAL':<28s}{_m(total)}   trainable {_m(trainable)}")
        rows.append((v, total, trainable))
        if v == "srwm":
            world = total - count(model.fm_head)[0]
            lines.append(f"  {'world only (no FM head)':<28s}{_m(world)}")
            rows.append(("srwm_world_only", world, world))
            bb = count(model.backbone)[0]
            rows.append(("lewm_backbone", bb, bb))
    if config_name == "paper":
        lines.append("\n## vs paper Table 7 (total = trainable in the paper)")
        lines.append(f"  {'row':<28s}{'counted':>9s}  {'paper':>9s}  ratio")
        for v, total, _ in rows:
            if v in TABLE7_M:
                ref = TABLE7_M[v] * 1e6
                lines.append(f"  {v:<28s}{_m(total)}  {_m(int(ref))}  {total / ref:5.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="paper", help="paper | cpu")
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="repeatable; default all")
    args = ap.parse_args(argv)
    print(summarize(args.config, args.variant))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
