"""Independent jobs (one hand session, one training run) run one after another in this process or as Ray
tasks, with the same code: a laptop runs ``engine="serial"`` (or a local Ray), a cluster passes its
``address``. Ray is optional (``pip install '.[ray]'``) and imported only when used.

Each job's failure is its own: :func:`run_jobs` yields ``(index, result, error)`` as jobs finish, an error
being the job's exception text, and the other jobs go on.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from traj2action.config import frozen

ENGINES = ("serial", "ray")


@frozen
class EngineConfig:
    """Where jobs run. ``workers``: CPUs a local Ray may use (None: all); ``address``: an existing Ray
    cluster ("auto" or host:port; implies Ray). ``task_cpus`` / ``task_gpus``: what each job declares to
    Ray's scheduler; ``threads``: torch threads each job uses (its thread budget), in either engine."""

    engine: str = "serial"
    workers: int | None = None
    address: str | None = None
    task_cpus: float = 1.0
    task_gpus: float = 0.0
    threads: int = 1

    def validate(self) -> EngineConfig:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.address and self.engine != "ray":
            raise ValueError("an address is a Ray cluster's: use engine 'ray'")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.task_cpus <= 0 or self.task_gpus < 0 or self.threads < 1:
            raise ValueError(f"task_cpus > 0, task_gpus >= 0 and threads >= 1 needed, got {self}")
        return self


def _guarded(fn: Callable[..., Any], threads: int, args: tuple) -> tuple[Any, str | None]:
    """Run ``fn(*args)`` with ``threads`` torch threads; (result, None) or (None, error text)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        return fn(*args), None
    except Exception as e:
        return None, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"
    finally:
        torch.set_num_threads(previous)


def start_ray(cfg: EngineConfig):
    """Connect to ``cfg.address`` or start a local Ray with ``cfg.workers`` CPUs; returns the module."""
    try:
        import ray
    except ImportError as e:
        raise ImportError("the Ray engine needs Ray: pip install '.[ray]' (or use the serial engine)") from e
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if cfg.address:
            kwargs["address"] = cfg.address
        else:
            kwargs["num_cpus"] = cfg.workers or os.cpu_count()
            # Ray starts its workers at nice 15 by default: beside any other busy process they then get a
            # thirtieth of a core (importing torch took 57 s instead of 3 here). These jobs are the work.
            os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(**kwargs)
    return ray


def run_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple],
    cfg: EngineConfig,
    desc: str = "jobs",
    progress: bool = True,
) -> Iterator[tuple[int, Any, str | None]]:
    """``fn(*jobs[i])`` for every i, yielding ``(i, result, error)`` as each finishes (serial: in order).
    ``fn`` and its arguments must be picklable for Ray (module-level functions, plain data)."""
    from tqdm import tqdm

    cfg = cfg.validate()
    bar = tqdm(total=len(jobs), desc=desc, unit="job", disable=not progress, dynamic_ncols=True)
    failed = 0
    try:
        if cfg.engine == "serial":
            for i, args in enumerate(jobs):
                result, error = _guarded(fn, cfg.threads, args)
                failed += error is not None
                bar.update(1)
                bar.set_postfix(failed=failed)
                yield i, result, error
            return
        ray = start_ray(cfg)
        remote = ray.remote(num_cpus=cfg.task_cpus, num_gpus=cfg.task_gpus, max_retries=0)(_guarded)
        pending = {remote.remote(fn, cfg.threads, args): i for i, args in enumerate(jobs)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i = pending.pop(ref)
                try:
                    result, error = ray.get(ref)
                except Exception as e:  # the worker died (killed, out of memory): this job fails alone
                    result, error = None, f"{type(e).__name__}: {e}"
                failed += error is not None
                bar.update(1)
                bar.set_postfix(failed=failed)
                yield i, result, error
    finally:
        bar.close()
