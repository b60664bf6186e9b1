"""Farm bakes on Dask distributed: a stage's uncached tasks run on a cluster's workers, results come back
as cache bytes and are written by the client, so the outputs are those of a local bake, byte for byte.

`connect("tcp://HOST:PORT")` joins a running scheduler; `connect("local:N")` starts a LocalCluster of N
worker processes (one thread each) on this machine. Each task goes to a worker with what it needs: its
receivers, settings and occluders, the structural occluder sets that many tasks share sent once per
worker (one graph task each, which a worker fetches once), not the level. A worker bakes the task with the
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
import warnings
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .extras import require
from .files import BakeError, sha256_bytes


@dataclass
class Farm:
    """A connected Dask client, and the LocalCluster it started (None when it joined a scheduler)."""

    client: Any
    cluster: Any = None

    def close(self) -> None:
        """Disconnect, and stop the cluster this farm started."""
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


def connect(address: str) -> Farm:
    """A farm on `address`: "tcp://HOST:PORT" (a running scheduler) or "local:N" (N local worker processes).
    Raises BakeError with the reason when it cannot connect or dask is not installed."""
    require("distributed", "--scheduler")
    from distributed import Client, LocalCluster
    try:
        if address.startswith("local:"):
            try:
                n = int(address.split(":", 1)[1])
            except ValueError:
                n = 0
            if n < 1:
                raise BakeError(f"--scheduler {address}: 'local:N' needs a worker count N >= 1")
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
            try:
                return Farm(Client(cluster), cluster)
            except Exception:
                cluster.close()
                raise
        return Farm(Client(address, timeout=30))
    except BakeError:
        raise
    except Exception as e:  # distributed raises OSError, TimeoutError, ValueError for bad addresses
        raise BakeError(f"--scheduler {address}: cannot connect ({type(e).__name__}: {e})") from None


def _remote(stage_name: str, tasks: list, occluders: list | None) -> list[tuple[bytes, int, float, dict]]:
    """On a worker: bake tasks with the worker's threads; structural ones sharing one occluder set get it
    apart (`occluders`, fetched once per worker; the stage builds its scene once for them all), self-AO
    ones (None) keep their own. Per task (cache bytes, rays, seconds, phase times)."""
    from distributed import get_worker

    from .registry import STAGES

    stage = STAGES[stage_name]
    threads = max(1, get_worker().state.nthreads)
    if occluders is not None:
        tasks = [dataclasses.replace(t, occluders=occluders) for t in tasks]
    results = stage.bake(tasks, threads)
    return [(stage.encode(r), int(r.rays), float(r.seconds), dict(getattr(r, "phases", {}) or {})) for r in results]


def _same(value):
    """The value itself: a graph task holding data the scheduler can recompute (`bake`)."""
    return value


def bake(farm: Farm, stage, tasks: list, progress: Callable[[int], None] | None = None) -> list:
    """Bake `tasks` of `stage` on the farm; results in task order, as `stage.bake` would give them (decoded
    from the workers' cache bytes, with this run's rays, seconds and phases).

    Structural tasks sharing an occluder set go in chunks, about two per worker, each one submission whose
    worker builds the set's scene once (the market tiled 10 times shares one 330k-triangle set among 117
    vertex tasks: built per task, it made the farm 3.6x slower than threads); self-AO tasks go one each."""
    from distributed import as_completed

    client = farm.client
    workers = max(1, len(client.scheduler_info().get("workers", {})))
    groups: dict[tuple, list[int]] = {}
    for i, task in enumerate(tasks):  # self-AO tasks' only occluder is their own object: nothing to share
        groups.setdefault(tuple(o.node for o in task.occluders) if task.structural else (), []).append(i)
    futures = {}
    for key, members in groups.items():
        # Each occluder set is one task of the graph (the scheduler holds its data, so it can be recomputed
        # when the worker holding it dies: data scattered with `Client.scatter` cannot); a worker fetches it
        # once and every chunk it bakes of that set shares it.
        occ = None
        if key:
            name = sha256_bytes("\0".join([client.id] + [o.geometry_hash for o in tasks[members[0]].occluders])
                                .encode())[:24]
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", "Sending large graph", UserWarning)
                occ = client.submit(_same, list(tasks[members[0]].occluders), pure=False, key=f"occluders-{name}")
        chunks = [[i] for i in members] if not key else np.array_split(members, min(len(members), 2 * workers))
        for chunk in chunks:
            chunk = [int(i) for i in chunk]
            # The chunk's own inputs (receivers, settings; a self-AO task keeps its occluders) travel in the
            # task graph, held by the scheduler: a task retried after its worker died needs them (data
            # scattered to that one worker would be lost with it). Dask's advice against graphs of
            # megabytes does not apply to inputs that are needed once each.
            light = [dataclasses.replace(tasks[i], occluders=[]) if key else tasks[i] for i in chunk]
            # A key naming every member (and this client): two bakes on one scheduler never share results.
            name = sha256_bytes("\0".join([client.id] + [tasks[i].key for i in chunk]).encode())[:24]
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", "Sending large graph", UserWarning)
                future = client.submit(_remote, stage.name, light, occ, pure=False, key=f"{stage.name}-{name}")
            futures[future] = chunk
    out: list = [None] * len(tasks)
    for future in as_completed(futures):
        try:
            done = future.result()
        except BakeError:
            raise
        except Exception as e:  # KilledWorker after the allowed failures, a lost scheduler, a worker's error
            names = ", ".join(tasks[i].name for i in futures[future])
            raise BakeError(f"{names}: farm task failed ({type(e).__name__}: {e})") from None
        for i, (data, rays, seconds, phases) in zip(futures[future], done):
            result = stage.decode(tasks[i], data)
            result.cached, result.rays, result.seconds = False, rays, seconds
            if hasattr(result, "phases"):
                result.phases = phases
            out[i] = result
            if progress:
                progress(rays)
    return out
