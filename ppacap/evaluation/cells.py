"""Independent experiment cells, run on one process, a local process pool or a Dask cluster."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from typing import TypeVar

Cell = TypeVar("Cell")
Result = TypeVar("Result")

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The thread pools a cell's libraries start (Open3D's and torch's OpenMP, numpy's BLAS), sized by these at load."""


@contextlib.contextmanager
def worker_threads(workers: int) -> Iterator[None]:
    """Processes spawned inside share the cores: each thread pool gets cores // workers threads (at least 1).

    Unbounded, every worker starts a thread per core; on 2 cores two study cells then took 265-309 s
    each instead of 154-174 s, with the same results. A variable the user set is kept.
    """
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    unset = [name for name in THREAD_VARIABLES if name not in os.environ]
    os.environ.update({name: threads for name in unset})
    try:
        yield
    finally:
        for name in unset:
            os.environ.pop(name, None)


def map_cells(
    function: Callable[[Cell], Result],
    cells: Sequence[Cell],
    *,
    on_result: Callable[[int, Result], None],
    scheduler: str | None = None,
    workers: int = 2,
) -> None:
    """``function`` of every cell, each result reported as ``on_result(position, result)`` as it finishes.

    ``function`` must be importable by name (a module-level function): the pool's workers and a
    Dask cluster receive it pickled. The results do not depend on where the cells run.
    """
    if not cells:
        return
    if scheduler is not None:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            futures = client.map(function, list(cells), pure=False)
            position_of = {future.key: position for position, future in enumerate(futures)}
            for future in as_completed(futures):
                on_result(position_of[future.key], future.result())
    elif workers <= 1 or len(cells) == 1:
        for position, cell in enumerate(cells):
            on_result(position, function(cell))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures import as_completed as completed

        # Forked workers would inherit warp's and torch's threads; spawn starts them clean.
        context = multiprocessing.get_context("spawn")
        with worker_threads(workers), ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {pool.submit(function, cell): position for position, cell in enumerate(cells)}
            for future in completed(futures):
                on_result(futures[future], future.result())
