"""Where batches run: on the local cores (a thread pool over the core, GIL released) or
on a Dask distributed cluster (``--scheduler``).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.sweep import runs  # runs.run_chunk looked up per call: one place to wrap it
from capper_tune.sweep.runs import RunMatrix, _Chunk

# --------------------------------------------------------------------------------------
# executing batches: local cores or a Dask cluster
# --------------------------------------------------------------------------------------




class _LocalRunner:
    def __init__(self, base: dict[str, Any], fidelity: str, threads: int | None):
        self.base, self.fidelity, self.threads = base, fidelity, threads
        self.where = f"local, {threads or os.cpu_count()} core thread(s)"

    def map(self, items: Iterable[tuple[int, RunMatrix]], window: int = 1) -> Iterator[tuple[int, _Chunk]]:
        for key, ov in items:
            yield key, runs.run_chunk(self.base, ov, self.fidelity, self.threads)

    def close(self) -> None:
        pass


class _DaskRunner:
    """Batches split into one task per worker thread; tasks carry only the override
    matrices, the twin's base run dict is scattered to every worker once."""

    def __init__(self, address: str, base: dict[str, Any], fidelity: str, threads: int | None):
        from dask.distributed import Client

        try:
            self.client = Client(address, timeout="20s")
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"cannot reach the Dask scheduler: {e}", key="--scheduler") from None
        try:
            self.client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            self.client.close()
            raise InputError("the Dask scheduler has no workers", key="--scheduler") from None
        self.nthreads = max(sum(self.client.nthreads().values()), 1)
        self.base = self.client.scatter([base], broadcast=True)[0]
        self.fidelity = fidelity
        # each worker thread runs one task at a time, so a task uses one core by default
        self.threads = threads or 1
        self.where = f"Dask {address}, {len(self.client.nthreads())} worker(s), {self.nthreads} thread(s)"
        self._inflight: deque[tuple[int, list[Any]]] = deque()

    def _submit(self, ov: RunMatrix) -> list[Any]:
        k = min(self.nthreads, len(ov))
        bounds = np.linspace(0, len(ov), k + 1).round().astype(int)
        return [self.client.submit(runs.run_chunk, self.base, ov[a:b], self.fidelity, self.threads, pure=False)
                for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]

    def _gather(self, futs: list[Any]) -> _Chunk:
        parts = self.client.gather(futs)
        return np.concatenate([p[0] for p in parts]), [e for p in parts for e in p[1]], np.concatenate([p[2] for p in parts])

    def map(self, items: Iterable[tuple[int, RunMatrix]], window: int = 1) -> Iterator[tuple[int, _Chunk]]:
        inflight = self._inflight
        for key, ov in items:
            inflight.append((key, self._submit(ov)))
            if len(inflight) >= window:
                k, futs = inflight.popleft()
                yield k, self._gather(futs)
        while inflight:
            k, futs = inflight.popleft()
            yield k, self._gather(futs)

    def close(self) -> None:
        for _, futs in self._inflight:
            self.client.cancel(futs)
        self._inflight.clear()
        self.client.close()
