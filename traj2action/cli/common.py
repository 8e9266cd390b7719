"""What several commands share on the command line (not a command itself)."""

from __future__ import annotations

import argparse


def add_engine_arguments(p: argparse.ArgumentParser, job: str, default: str = "auto") -> None:
    """Where the independent jobs (one per ``job``) run: ``traj2action.parallel``."""
    p.add_argument(
        "--engine",
        choices=("auto", "serial", "ray"),
        default=default,
        help="ray: a local Ray (or --address); serial: in this process; auto: ray when installed",
    )
    p.add_argument("--workers", type=int, help="CPUs a local Ray may use (default: all)")
    p.add_argument("--address", help="an existing Ray cluster (host:port or auto)")
    p.add_argument("--task-cpus", type=float, default=1.0, help=f"CPUs each {job} job declares to Ray")
    p.add_argument("--task-gpus", type=float, default=0.0, help=f"GPUs each {job} job declares to Ray")
    p.add_argument("--threads", type=int, default=1, help=f"torch threads of each {job} job")


def engine_config(args: argparse.Namespace):
    """The :class:`traj2action.parallel.EngineConfig` of the engine arguments."""
    import importlib.util

    from traj2action.parallel import EngineConfig

    engine = args.engine
    if engine == "auto":
        engine = "ray" if importlib.util.find_spec("ray") else "serial"
    if args.address or args.workers:  # a cluster, or a number of local workers, is a Ray request
        engine = "ray"
    return EngineConfig(
        engine=engine,
        workers=args.workers,
        address=args.address,
        task_cpus=args.task_cpus,
        task_gpus=args.task_gpus,
        threads=args.threads,
    ).validate()
