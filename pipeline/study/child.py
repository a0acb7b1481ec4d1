"""A function run in a child process and polled without blocking (the study's side-by-side stages:
falsification searches and IQC analyses), and where in the project an exception arose.

Children are started fresh ("spawn"), not forked: the parent has run the compiled (JAX) loops,
whose threads a forked child inherits in whatever state they were, and the study's forked error
stages deadlocked at their first compiled simulation (all three children asleep on a futex, at 2
to 4 % of a core, 19:49-19:51 on 2026-12-20). The function goes to the child by value
(``cloudpickle``: closures over the study's models); the child's log records come back to the
parent's handlers (the study log and its progress lines) through the result queue.

Children run side by side on the machine's cores, so each uses one BLAS thread unless the user
chose a number (``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` set). On the project's 2-core
machine, two children each solving 4 IPM iterations of ``benchmarks/bench_iqc.py``'s case took
4.3 and 4.6 s with one thread each, 20.6 and 21.1 s with two. ``python -m pipeline`` sets one
thread before numpy loads (:mod:`pipeline.study.threads`); a study started from Python gets the same
in its children this way.
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def origin(exc: BaseException) -> str:
    """The project module (file:line) where an exception was raised."""
    tb, where = exc.__traceback__, "unknown code"
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if any(part in name for part in ("/lftgym/", "/pipeline/", "/agents/")):
            where = f"{Path(name).parent.name}/{Path(name).name}:{tb.tb_lineno}"
        tb = tb.tb_next
    return where


def _blas_threads():
    """One BLAS thread for the body of a child, unless the user chose (a context manager)."""
    if os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS"):
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


class _ToParent(logging.handlers.QueueHandler):
    """A child's log records, formatted, onto its result queue as ``("log", record)``."""

    def enqueue(self, record: logging.LogRecord) -> None:
        self.queue.put(("log", record))


def _child(payload: bytes, queue, parent: int, level: int) -> None:
    import threading

    import cloudpickle

    def watchdog() -> None:           # end with the parent, also when it is killed without cleanup
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()
    logger = logging.getLogger("lftgym")
    logger.setLevel(level)
    logger.addHandler(_ToParent(queue))
    try:
        fn = cloudpickle.loads(payload)
        with _blas_threads():
            queue.put(("ok", fn()))
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, which re-raises
        queue.put(("error", f"{type(exc).__name__} in {origin(exc)}: {exc}"))


class Child:
    """``fn()`` in a fresh child process, polled without blocking; its log records are handled
    by the parent's loggers as they arrive."""

    def __init__(self, fn: Callable[[], Any]) -> None:
        import multiprocessing as mp

        import cloudpickle
        ctx = mp.get_context("spawn")
        self.queue = ctx.Queue()
        level = logging.getLogger("lftgym.pipeline").getEffectiveLevel()
        self.proc = ctx.Process(target=_child, args=(cloudpickle.dumps(fn), self.queue, os.getpid(), level),
                                daemon=True)
        self.start = time.perf_counter()
        self.proc.start()

    def poll(self) -> tuple[str, Any] | None:
        """``("ok", value)`` or ``("error", message)`` once it has ended, else None."""
        import queue as queues
        while True:
            alive = self.proc.is_alive()
            try:
                item = self.queue.get(timeout=0.0 if alive else 1.0)
            except queues.Empty:
                return None if alive else ("error", f"the child process ended without a result "
                                                    f"(exit code {self.proc.exitcode}; out of memory?)")
            if item[0] != "log":
                return item
            logging.getLogger(item[1].name).handle(item[1])

    def stop(self) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
        self.proc.join()


class Children:
    """Up to ``workers`` :class:`Child` processes at once, each under a tag; all stopped on exit.

    Use as a context manager: :meth:`start` while :meth:`free`, then :meth:`ended` for those
    that have finished (or run past ``time_limit`` seconds, which are stopped and reported with
    ``out = None``).
    """

    def __init__(self, workers: int, time_limit: float | None = None) -> None:
        self.workers, self.time_limit = max(1, workers), time_limit
        self.running: dict[Any, Child] = {}

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc) -> None:
        for child in self.running.values():
            child.stop()

    def __len__(self) -> int:
        return len(self.running)

    def free(self) -> bool:
        """Whether another child may start."""
        return len(self.running) < self.workers

    def start(self, tag, fn: Callable[[], Any]) -> None:
        """Run ``fn()`` in a new child process under ``tag``."""
        self.running[tag] = Child(fn)

    def ended(self) -> list[tuple[Any, tuple[str, Any] | None, float]]:
        """``(tag, out, seconds)`` of the children that ended since the last call (``out`` of
        :meth:`Child.poll`, None past the time limit); waits 0.2 s first when none has."""
        out = []
        for tag, child in list(self.running.items()):
            result = child.poll()
            seconds = time.perf_counter() - child.start
            if result is None and (self.time_limit is None or seconds < self.time_limit):
                continue
            child.stop()
            del self.running[tag]
            out.append((tag, result, seconds))
        if not out and self.running:
            time.sleep(0.2)
        return out
