"""Worker processes that build their state once and then serve tasks.

A ``WorkerSpec`` is a picklable description of a worker (a dataset's grid and config, say); its
``build()`` makes the worker in the process that will use it (power-flow engines, LP solvers: state
too costly to build per task, and not picklable), and the worker's ``run(task)`` serves one task.
``ProcessPool`` starts processes that each build their worker once and then run the tasks handed to
them, one at a time, each answering on a pipe of its own; the Ray executor
(``gridrl.scenarios.executors``) holds such a worker in each actor. Users: the dataset's chunks
(``gridrl.scenarios.dataset_chunks``) and the time-domain campaign's replays (``gridrl.verify``).

An exception raised by a task (or by ``build``) is raised again in the process that handed it out,
with the worker's traceback as its cause; a worker process that dies is an error too. A worker
process exits when the process that started it is gone.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import threading
import time
import traceback
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any, Protocol

#: seconds between a worker process's checks that the process that started it is still there
PARENT_CHECK_S = 1.0
#: seconds a worker process is given to stop after it is asked to, before it is terminated
STOP_TIMEOUT_S = 10.0


class Worker(Protocol):
    """Serves tasks with the state it was built with."""

    def run(self, task: Any) -> Any: ...


class WorkerSpec(Protocol):
    """A picklable description of a ``Worker``, built in the process that will use it."""

    def build(self) -> Worker: ...


class RemoteTraceback(Exception):
    """The traceback, in a worker process, of an exception raised again here (its ``__cause__``)."""

    def __str__(self) -> str:
        return self.args[0]


class WorkerDiedError(RuntimeError):
    """A worker process ended while it was running a task."""


def _failure(err: BaseException) -> tuple[BaseException, str]:
    """An exception and its traceback, as sent back to the pool (the exception as text when it does not
    pickle)."""
    text = "".join(traceback.format_exception(err))
    try:
        pickle.dumps(err)
    except Exception:
        err = RuntimeError(f"{type(err).__name__}: {err}")
    return err, text


def _exit_with_parent(parent_pid: int) -> None:
    while True:
        time.sleep(PARENT_CHECK_S)
        if os.getppid() != parent_pid:
            os._exit(1)


def _serve(spec: WorkerSpec, conn: Connection, parent_pid: int) -> None:
    """A worker process: build the worker, then run each task received on ``conn`` and send back
    ``(True, result)`` or ``(False, (exception, traceback))``, until ``None`` comes."""
    threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()
    worker, failed = None, None
    try:
        worker = spec.build()
    except Exception as err:
        failed = _failure(err)
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        if worker is None:
            conn.send((False, failed))
            continue
        try:
            answer = (True, worker.run(task))
        except Exception as err:
            answer = (False, _failure(err))
        try:
            conn.send(answer)
        except Exception as err:  # a result that does not pickle
            conn.send((False, _failure(err)))


@dataclass(eq=False)
class _Process:
    process: multiprocessing.process.BaseProcess
    conn: Connection


class ProcessPool:
    """``n_workers`` processes, each building ``spec.build()`` once and then running tasks with it.

    ``start_method``: "fork" (the workers inherit this process's imports and memory) or "spawn" (fresh
    interpreters: ``spec`` is pickled). ``imap_unordered(tasks)`` yields the results as they finish,
    ``imap(tasks)`` in the tasks' order; a task goes to the next idle worker. Use as a context manager:
    on leaving it the workers are stopped (terminated, when leaving on an exception).
    """

    def __init__(self, spec: WorkerSpec, n_workers: int, start_method: str = "fork"):
        context = multiprocessing.get_context(start_method)
        self._workers: list[_Process] = []
        try:
            for _ in range(n_workers):
                here, there = context.Pipe()
                process = context.Process(target=_serve, args=(spec, there, os.getpid()))
                process.start()
                there.close()
                self._workers.append(_Process(process, here))
        except BaseException:
            self.close(terminate=True)
            raise

    def __enter__(self) -> ProcessPool:
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(terminate=kind is not None)

    def imap_unordered(self, tasks: Iterable) -> Iterator:
        """Run ``tasks``; yields each one's result as it finishes."""
        for _, result in self._run(tasks):
            yield result

    def imap(self, tasks: Iterable) -> Iterator:
        """Run ``tasks``; yields their results in the tasks' order."""
        done, position = {}, 0
        for index, result in self._run(tasks):
            done[index] = result
            while position in done:
                yield done.pop(position)
                position += 1

    def _run(self, tasks: Iterable) -> Iterator[tuple[int, Any]]:
        """(position of the task, its result) as each task finishes."""
        queue, idle = deque(enumerate(tasks)), list(self._workers)
        running: dict[_Process, int] = {}  # worker -> position of its task
        while queue or running:
            while queue and idle:
                worker, (index, task) = idle.pop(0), queue.popleft()
                worker.conn.send(task)
                running[worker] = index
            ready = set(wait([w.conn for w in running] + [w.process.sentinel for w in running]))
            for worker, index in list(running.items()):
                answer = None
                if worker.conn.poll():
                    try:
                        answer = worker.conn.recv()
                    except EOFError:  # its end of the pipe closed: the process ended
                        pass
                if answer is None:
                    if worker.process.sentinel not in ready and worker.process.is_alive():
                        continue
                    worker.process.join()
                    raise WorkerDiedError(
                        f"worker process {worker.process.pid} ended (exit code {worker.process.exitcode}) "
                        f"while running task {index}"
                    )
                del running[worker]
                ok, value = answer
                if not ok:
                    err, text = value
                    raise err from RemoteTraceback(text)
                idle.append(worker)
                yield index, value

    def close(self, terminate: bool = False) -> None:
        """Stop the workers: ask them to (``terminate``: terminate them at once) and wait for them."""
        for w in self._workers:
            if terminate:
                w.process.terminate()
            else:
                try:
                    w.conn.send(None)
                except OSError:  # already gone
                    pass
        for w in self._workers:
            w.process.join(STOP_TIMEOUT_S)
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
            w.conn.close()
        self._workers = []
