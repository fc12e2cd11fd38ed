"""Where a dataset's chunks are solved beyond this process: on Ray actors (``make_dataset(executor="ray")``).

Each Ray actor (``WorkerActor``) holds one worker built from a spec (``gridrl.scenarios.workers``):
for a dataset the ``ChunkSolver`` of the grid and config (``ChunkSolverSpec``), built once, which
solves whole chunks, one at a time, with the chunk seeds of the local executor; the dataset is the
same, bit for bit, as the local executor's (see ``gridrl.scenarios.dataset``). The actors return a
chunk's arrays through Ray's object store and this process writes them to the work folder, so the
cluster's nodes need no shared file system for a dataset. An actor whose process or node dies is
restarted by Ray (``max_restarts=-1``, rebuilding its problem), and the chunk it was solving is run
again, whole, on the next free actor: a chunk is collected once, so nothing is lost or duplicated.

Also the Ray connection used by the training collector (``gridrl.training``): ``resolve_ray_address``
and ``check_ray`` refuse a missing ``ray`` or an unreachable address in one line before any work.
``ray`` is imported only here, and only when asked for: the base package does not need it.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator

from gridrl.scenarios.dataset_chunks import ChunkSolverSpec, ChunkTask
from gridrl.scenarios.workers import WorkerSpec

log = logging.getLogger(__name__)

#: how often a chunk may be started on a worker that then dies before it is given up
MAX_CHUNK_ATTEMPTS = 3
#: ``ray.init(_system_config=)`` of a local cluster started here: Ray runs its workers 15 nicer than itself by
#: default, which on a machine shared with other work starves them (minutes to start an actor at load 8 on 2 cores)
LOCAL_SYSTEM_CONFIG = {"worker_niceness": 0}
#: seconds between calls to a restarting worker until it answers
PROBE_INTERVAL_S = 1.0
#: seconds to wait for a TCP connection to a given Ray address before refusing it
CONNECT_TIMEOUT_S = 5.0


def resolve_ray_address(address: str | None) -> str | None:
    """The Ray cluster to use: ``address``, else the ``RAY_ADDRESS`` environment variable, else None
    (a local cluster started for the run and shut down after it)."""
    address = address or os.environ.get("RAY_ADDRESS") or None
    return None if address in (None, "", "local") else str(address)


def check_ray(address: str | None, key: str, error: type[Exception], needs: str) -> str | None:
    """Import ``ray`` and check that ``address`` (after ``resolve_ray_address``) accepts a TCP connection;
    returns the resolved address. Raises ``error`` (an ``InputError``) naming ``key`` (the address) or
    ``needs`` (the choice that asked for Ray, when it is not installed) otherwise."""
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise error(f"{needs}: needs Ray, which is not installed ({err}); pip install 'gridrl[distributed]'") from None
    address = resolve_ray_address(address)
    if address is None or address == "auto":  # "auto": ray.init finds the cluster started on this machine
        return address
    hostport = address.split("://", 1)[-1].rsplit("/", 1)[0]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise error(f"{key}={address!r}: not a Ray address (host:port, ray://host:port or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise error(f"{key}={address!r}: Ray cluster not reachable ({err})") from None
    return address


def init_ray(address: str | None, local_cpus: int, key: str, error: type[Exception]) -> bool:
    """Connect to the Ray cluster at ``address`` (None: start a local one with ``local_cpus`` CPUs).
    Returns True when this call started Ray in this process (the caller shuts it down after use)."""
    import ray

    if ray.is_initialized():
        return False
    kwargs = (
        dict(address="local", num_cpus=local_cpus, _system_config=LOCAL_SYSTEM_CONFIG)
        if address is None
        else dict(address=address)
    )
    try:
        ray.init(**kwargs, include_dashboard=False, logging_level=logging.WARNING)
    except ConnectionError as err:
        raise error(f"{key}={address!r}: cannot connect to the Ray cluster ({err})") from None
    return True


class WorkerActor:
    """A Ray actor's state: the worker ``spec.build()`` makes, built once (again when Ray restarts it)."""

    def __init__(self, spec: WorkerSpec):
        self.worker = spec.build()

    def pid(self) -> int:
        return os.getpid()

    def run(self, task):
        """The worker's ``run(task)``."""
        return self.worker.run(task)


def start_workers(spec: WorkerSpec, n_workers: int, cpus_each: int) -> list:
    """``n_workers`` Ray actors (``WorkerActor`` of ``spec``), each reserving ``cpus_each`` CPUs, fewer when
    the cluster has fewer CPUs (said in a warning), restarted by Ray whenever they die. Ray must be
    initialised."""
    import ray

    cpus = float(ray.cluster_resources().get("CPU", 0.0))
    fit = max(1, int(cpus // cpus_each))
    if fit < n_workers:
        log.warning("Ray cluster has %g CPUs: %d workers instead of %d", cpus, fit, n_workers)
        n_workers = fit
    actor = ray.remote(num_cpus=cpus_each, max_restarts=-1, max_task_retries=0)(WorkerActor)
    return [actor.remote(spec) for _ in range(n_workers)]


def start_chunk_workers(grid, config, n_workers: int) -> list:
    """``start_workers`` of the dataset's ``ChunkSolverSpec(grid, config)``, ``config.n_threads`` CPUs each."""
    return start_workers(ChunkSolverSpec(grid, config), n_workers, config.n_threads)


def map_chunks(workers: list, tasks: list[ChunkTask]) -> Iterator[tuple]:
    """Run ``tasks`` (``(chunk, seed_sequence)``) on the actors ``workers``, one chunk per actor at a
    time in the order given; yields each chunk's ``(index, parts, stats)`` once, as it finishes. A
    chunk whose actor died is put back at the front and run again (``MAX_CHUNK_ATTEMPTS`` at most); the
    actor, restarted by Ray, gets chunks again once it answers. An exception raised by the chunk itself
    is raised here."""
    import ray
    from ray.exceptions import RayActorError

    queue, idle, running, probing, attempts = deque(tasks), list(workers), {}, {}, {}
    while queue or running:
        while queue and idle:
            worker, task = idle.pop(0), queue.popleft()
            attempts[task[0].index] = attempts.get(task[0].index, 0) + 1
            running[worker.run.remote(task)] = (worker, task)
        (ref,), _ = ray.wait(list(running) + list(probing), num_returns=1)
        if ref in probing:  # a restarted actor: idle once it answers (a call to a restarting one fails at once)
            worker = probing.pop(ref)
            try:
                ray.get(ref)
                idle.append(worker)
            except RayActorError:
                time.sleep(PROBE_INTERVAL_S)
                probing[worker.pid.remote()] = worker
            continue
        worker, task = running.pop(ref)
        try:
            result = ray.get(ref)
        except RayActorError as err:
            index = task[0].index
            if attempts[index] >= MAX_CHUNK_ATTEMPTS:
                raise RuntimeError(f"chunk {index}: its Ray worker died {attempts[index]} times") from err
            log.warning("chunk %d: its Ray worker died (%s); running it again", index, type(err).__name__)
            queue.appendleft(task)
            probing[worker.pid.remote()] = worker
            continue
        except ray.exceptions.RayTaskError as err:
            raise err.as_instanceof_cause() from None
        idle.append(worker)
        yield result


def run_chunks_on_ray(
    grid, config, tasks: list, on_result: Callable[[tuple], None], address: str | None, key: str, error: type
) -> None:
    """Solve ``tasks`` on ``config.n_workers`` Ray actors, calling ``on_result((index, parts, stats))``
    in this process for each chunk as it finishes. ``address``: see ``resolve_ray_address``."""
    import ray

    started = init_ray(
        resolve_ray_address(address), max(os.cpu_count() or 1, config.n_workers * config.n_threads), key, error
    )
    workers = []
    try:
        workers = start_chunk_workers(grid, config, min(config.n_workers, len(tasks)))
        for result in map_chunks(workers, tasks):
            on_result(result)
    finally:
        for worker in workers:
            ray.kill(worker, no_restart=True)
        if started:
            ray.shutdown()
