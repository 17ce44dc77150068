"""The executor flags `srwm-label build` and `srwm-eval run` share (``srwm.executors.ExecutorSpec``)."""

from __future__ import annotations

import argparse

from srwm.executors import EXECUTORS, ExecutorSpec


def add_executor_args(p: argparse.ArgumentParser, what: str) -> None:
    g = p.add_argument_group("executor (datatrove)")
    g.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="local processes (default), a Slurm job array per stage, or Ray tasks")
    g.add_argument("--workers", type=int, default=1, help=f"{what} running at once (local processes, Ray tasks, "
                                                          "Slurm array throttle)")
    g.add_argument("--tasks", type=int, default=None, help="datatrove ranks, each a contiguous block of shards "
                                                           "(default: one a shard)")
    g.add_argument("--logging-dir", default=None, help="datatrove folder: completion markers, per-rank logs, "
                                                       "stats (must be shared by every node)")
    g.add_argument("--retries", type=int, default=2, help="runs of a raising shard after its first, before it "
                                                          "is named as failed")
    g.add_argument("--cpus-per-task", type=int, default=1)
    g.add_argument("--mem-per-cpu-gb", type=float, default=2.0)
    g.add_argument("--gpus-per-task", type=float, default=0,
                   help="GPUs a rank asks for; Ray takes fractions (0.25: four simulator-bound ranks a GPU)")
    g.add_argument("--slurm-partition", default=None)
    g.add_argument("--slurm-time", default="24:00:00", help="time limit of one rank (sbatch --time)")
    g.add_argument("--slurm-qos", default="normal")
    g.add_argument("--slurm-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="extra sbatch option, e.g. account=proj or gres=gpu:1 (repeatable)")
    g.add_argument("--venv", default=None, help="Slurm: activate script sourced by every job "
                                                "(default: this interpreter's .venv/bin/activate)")
    g.add_argument("--ray-address", default=None, help="Ray cluster to join (default: RAY_ADDRESS, else a "
                                                       "one-machine Ray with --workers CPUs)")


def spec_from_args(args, job_name: str) -> ExecutorSpec:
    sbatch = {}
    for kv in args.slurm_arg:
        key, sep, value = kv.partition("=")
        if not sep:
            raise ValueError(f"--slurm-arg {kv!r}: KEY=VALUE")
        sbatch[key.lstrip("-")] = value
    return ExecutorSpec(kind=args.executor, workers=args.workers, tasks=args.tasks, logging_dir=args.logging_dir,
                        retries=args.retries, cpus_per_task=args.cpus_per_task, mem_per_cpu_gb=args.mem_per_cpu_gb,
                        gpus_per_task=args.gpus_per_task, partition=args.slurm_partition, time=args.slurm_time,
                        qos=args.slurm_qos, venv_path=args.venv, sbatch_args=sbatch, job_name=job_name,
                        ray_address=args.ray_address)


def describe_submission(report: dict) -> str:
    return "; ".join(f"{name}: {s['tasks']} rank(s), Slurm job {s.get('job_id')}" for name, s in report["stages"].items())


__all__ = ["add_executor_args", "spec_from_args", "describe_submission"]
