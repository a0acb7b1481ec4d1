"""A function run in a forked child process and polled without blocking (the study's side-by-side
stages: falsification searches and IQC analyses), and where in the project an exception arose.

Children run side by side on the machine's cores, so each uses one BLAS thread unless the user
chose a number (``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` set). On the project's 2-core
machine, two children each solving 4 IPM iterations of ``benchmarks/bench_iqc.py``'s case took
4.3 and 4.6 s with one thread each, 20.6 and 21.1 s with two. ``python -m pipeline`` sets one
thread before numpy loads (:mod:`pipeline.study.threads`); a study started from Python gets the same
in its children this way.
"""

from __future__ import annotations

import contextlib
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


def _child(fn, queue, parent: int) -> None:
    import threading

    def watchdog() -> None:           # end with the parent, also when it is killed without cleanup
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()
    try:
        with _blas_threads():
            queue.put(("ok", fn()))
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, which re-raises
        queue.put(("error", f"{type(exc).__name__} in {origin(exc)}: {exc}"))


class Child:
    """``fn()`` in a forked child process, polled without blocking."""

    def __init__(self, fn: Callable[[], dict]) -> None:
        import multiprocessing as mp
        ctx = mp.get_context("fork")
        self.queue = ctx.Queue()
        self.proc = ctx.Process(target=_child, args=(fn, self.queue, os.getpid()), daemon=True)
        self.start = time.perf_counter()
        self.proc.start()

    def poll(self) -> tuple[str, Any] | None:
        """``("ok", value)`` or ``("error", message)`` once it has ended, else None."""
        import queue as queues
        alive = self.proc.is_alive()
        try:
            return self.queue.get(timeout=0.0 if alive else 1.0)
        except queues.Empty:
            return None if alive else ("error", f"the child process ended without a result "
                                                f"(exit code {self.proc.exitcode}; out of memory?)")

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
