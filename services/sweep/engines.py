"""Where offline runs execute: this process, a local process pool, dask.distributed or ray."""

from __future__ import annotations

from typing import Callable, Iterable

from .build import RunTask
from .spec import SpecError


ENGINES = ("local", "dask", "ray")
DASK_CONNECT_TIMEOUT_S = 20.0


class EngineError(RuntimeError):
    """The engine cannot run (scheduler unreachable): one line for the user, exit 2."""


class Engine:
    """Runs offline tasks; yields records as they finish."""

    def __init__(self, kind: str, workers: int, scheduler: str | None,
                 scheduler_timeout_s: float = DASK_CONNECT_TIMEOUT_S) -> None:
        self.kind, self.workers, self.scheduler = kind, workers, scheduler
        self.scheduler_timeout_s = scheduler_timeout_s

    def map(self, fn: Callable[[RunTask], dict], tasks: list[RunTask]) -> Iterable[dict]:
        if self.kind == "dask":
            yield from self._dask(fn, tasks)
        elif self.kind == "ray":
            yield from self._ray(fn, tasks)
        elif self.workers <= 1 or len(tasks) <= 1:
            for t in tasks:
                yield fn(t)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            ctx = mp.get_context("spawn")  # no fork of a process holding numba / zenoh / threads
            with ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)), mp_context=ctx) as pool:
                futures = [pool.submit(fn, t) for t in tasks]
                for f in as_completed(futures):
                    yield f.result()

    def _dask(self, fn, tasks):
        """On the scheduler ``--scheduler tcp://host:8786`` (its workers need the same lbcs-swarm
        installed), else on a cluster of ``workers`` processes of this machine, bound to loopback."""
        import logging

        from dask.distributed import Client, LocalCluster, as_completed

        for name in ("distributed", "dask"):  # their INFO lines would drown the sweep's own output
            logger = logging.getLogger(name)
            logger.setLevel(max(logger.getEffectiveLevel(), logging.WARNING))
        if self.scheduler:
            try:
                client = Client(self.scheduler, timeout=self.scheduler_timeout_s)
            except (OSError, TimeoutError, ValueError) as exc:
                raise EngineError(f"--scheduler {self.scheduler}: cannot reach the dask scheduler "
                                  f"({type(exc).__name__}: {exc})") from None
            cluster = None
        else:
            cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
        try:
            futures = client.map(fn, tasks, pure=False)
            for f in as_completed(futures):
                yield f.result()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    def _ray(self, fn, tasks):
        import ray

        ray.init(address=self.scheduler or None, num_cpus=None if self.scheduler else self.workers,
                 ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(t) for t in tasks]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                yield ray.get(done[0])
        finally:
            ray.shutdown()


def check_engine(kind: str) -> None:
    """A clear error when the optional framework is missing."""
    if kind == "dask":
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise SpecError("--engine", "dask is not installed: pip install 'lbcs-swarm[sweep]' "
                                        "(or pip install 'dask[distributed]')") from None
    elif kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise SpecError("--engine", "ray is not installed: pip install 'ray'") from None
