"""Farm bakes on Dask distributed: a stage's uncached tasks run on a cluster's workers, results come back
as cache bytes and are written by the client, so the outputs are those of a local bake, byte for byte.

`connect("tcp://HOST:PORT")` joins a running scheduler; `connect("local:N")` starts a LocalCluster of N
worker processes (one thread each) on this machine. Each task goes to a worker with what it needs: its
receivers, settings and occluders, the structural occluder sets that many tasks share scattered once to
every worker (`Client.scatter(..., broadcast=True)`), not the level. A worker bakes the task with the
stage's own `bake` and returns `encode(result)` (the cache bytes, no timings) and its rays, seconds and
phase times; the client decodes it exactly as it would read the cache. Results do not depend on where or
with how many threads a task ran (the estimator's rays depend on receiver identity only), so a farm's
bytes equal `--jobs N`'s. A worker that dies mid-task is replaced by its nanny and Dask runs the task
again elsewhere (`allowed-failures`, 3 by default): the bake finishes with the same bytes.

Dask is imported only here, and this module only when a scheduler is named: the default path is
unchanged.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

from .files import BakeError


@dataclass
class Farm:
    """A connected Dask client, and the LocalCluster it started (None when it joined a scheduler)."""

    client: Any
    cluster: Any = None
    address: str = ""

    def close(self) -> None:
        """Disconnect, and stop the cluster this farm started."""
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def connect(address: str) -> Farm:
    """A farm on `address`: "tcp://HOST:PORT" (a running scheduler) or "local:N" (N local worker processes).
    Raises BakeError with the reason when it cannot connect or dask is not installed."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise BakeError("--scheduler: dask distributed is not installed (pip install 'distributed')") from None
    try:
        if address.startswith("local:"):
            try:
                n = int(address.split(":", 1)[1])
            except ValueError:
                n = 0
            if n < 1:
                raise BakeError(f"--scheduler {address}: 'local:N' needs a worker count N >= 1")
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
            return Farm(Client(cluster), cluster, address)
        return Farm(Client(address, timeout=30), None, address)
    except BakeError:
        raise
    except Exception as e:  # distributed raises OSError, TimeoutError, ValueError for bad addresses
        raise BakeError(f"--scheduler {address}: cannot connect ({type(e).__name__}: {e})") from None


def _remote(stage_name: str, task, occluders: list) -> tuple[bytes, int, float, dict]:
    """On a worker: bake one task (its occluders given apart, scattered once per worker) with the worker's
    threads; (cache bytes, rays, seconds, phase times)."""
    from distributed import get_worker

    from .registry import STAGES

    stage = STAGES[stage_name]
    threads = max(1, get_worker().state.nthreads)
    result = stage.bake([dataclasses.replace(task, occluders=occluders)], threads)[0]
    return stage.encode(result), int(result.rays), float(result.seconds), dict(getattr(result, "phases", {}) or {})


def bake(farm: Farm, stage, tasks: list, progress: Callable[[int], None] | None = None) -> list:
    """Bake `tasks` of `stage` on the farm; results in task order, as `stage.bake` would give them (decoded
    from the workers' cache bytes, with this run's rays, seconds and phases)."""
    from distributed import as_completed

    client = farm.client
    shared: dict[tuple, Any] = {}
    futures = {}
    for i, task in enumerate(tasks):
        key = tuple(o.node for o in task.occluders)
        if key and key not in shared:  # one copy per worker of each occluder set, not one per task
            shared[key] = client.scatter(list(task.occluders), broadcast=True, hash=False)
        light = dataclasses.replace(task, occluders=[])
        futures[client.submit(_remote, stage.name, light, shared[key] if key else [], pure=False,
                              key=f"{stage.name}-{i}-{task.key[:16]}")] = i
    out: list = [None] * len(tasks)
    for future in as_completed(futures):
        i = futures[future]
        data, rays, seconds, phases = future.result()
        result = stage.decode(tasks[i], data)
        result.cached, result.rays, result.seconds = False, rays, seconds
        if hasattr(result, "phases"):
            result.phases = phases
        out[i] = result
        if progress:
            progress(rays)
    return out
