"""One BLAS thread for the study's commands, unless the caller chose (import before numpy).

The study's linear algebra is many small dense problems; on the 2-core machines of this project
OpenBLAS's threads only contend: measured with ``benchmarks/bench_iqc.py``'s "large" case
(IPM, idle machine) 62 s with one thread against 80 s with two, and 20-85x slowdowns of the
structured LPV reduction and of CMA-ES on a loaded machine. Set ``OPENBLAS_NUM_THREADS`` yourself
to override. PyTorch's own threads (the CFNN) are not affected.
"""

from __future__ import annotations

import os


def single_threaded_blas(openmp: bool = False) -> None:
    """``OPENBLAS_NUM_THREADS=1`` (and ``OMP_NUM_THREADS=1`` with ``openmp``, which also limits
    PyTorch) unless set; takes effect only if numpy has not been imported yet."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if openmp:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
