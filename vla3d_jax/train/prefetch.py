"""Batches for the training loop, taken from a data iterator and placed on the mesh.

`Prefetcher(it, mesh, depth).next()` gives `(batch, data_state)`: the batch sharded over the
mesh (`sharding.shard_batch`) and the iterator's state right after it was taken, which is what
a checkpoint taken after training on that batch must record for an exact resume. With `depth` > 0
a background thread keeps up to `depth` batches ready on the devices, so taking the next batch
and copying it to the devices overlap the loop's dispatch of the step instead of following it;
with 0 each batch is taken when asked for. The batches are the same either way.

With a thread, `next()` waits at most `timeout_s` for a batch and then raises `TimeoutError`:
an iterator that never returns (a Grain worker process that died while starting leaves the
loader waiting forever) stops the run with a message instead of hanging it.
"""

import copy
import queue
import threading
from typing import Any

from jax.sharding import Mesh

from vla3d_jax import sharding

_END = object()  # the iterator ran out


def _take(it: Any, mesh: Mesh) -> tuple[Any, Any]:
    # A copy: an iterator may hand out its live state, which the next batch would change.
    return sharding.shard_batch(next(it), mesh), copy.deepcopy(it.get_state())


class Prefetcher:
    """`next()` -> `(batch, data_state)` (StopIteration when `it` runs out); at most `limit`
    batches are taken from `it`. `close()` stops the thread, which touches `it` only between
    the constructor and `close`, and says whether it had taken batches that `next()` never gave
    out (the caller may then rewind `it` with `set_state`). With `depth` > 0, `next()` raises
    `TimeoutError` after waiting `timeout_s` for a batch (0: no limit); the thread is then left
    to itself (a daemon: it cannot be stopped inside `it`), `blocked` is set, and `close()` does
    not wait for it."""

    def __init__(self, it: Any, mesh: Mesh, depth: int, limit: int, timeout_s: float = 0.0):
        if depth < 0:
            raise ValueError(f"prefetch depth must be >= 0, got {depth}")
        if timeout_s < 0:
            raise ValueError(f"prefetch timeout_s must be >= 0, got {timeout_s}")
        self._it, self._mesh, self._depth, self._limit = it, mesh, depth, limit
        self._timeout = timeout_s or None
        self.blocked = False  # no batch came within the timeout: the iterator is stuck
        self._taken = self._given = 0
        self._stop = threading.Event()
        self._queue: queue.Queue = queue.Queue(max(depth, 1))
        self._thread = None
        if depth:
            self._thread = threading.Thread(target=self._fill, name="batch-prefetch", daemon=True)
            self._thread.start()

    def _fill(self) -> None:
        while not self._stop.is_set():
            try:
                if self._taken >= self._limit:
                    raise StopIteration
                item = _take(self._it, self._mesh)
                self._taken += 1
            except StopIteration:
                item = _END
            except BaseException as err:  # noqa: BLE001 - raised again in the loop's thread
                item = err
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item is _END or isinstance(item, BaseException):
                return

    def next(self) -> tuple[Any, Any]:
        if not self._depth:
            if self._given >= self._limit:
                raise StopIteration
            item = _take(self._it, self._mesh)
            self._given += 1
            return item
        try:
            item = self._queue.get(timeout=self._timeout)
        except queue.Empty:
            self.blocked = True
            raise TimeoutError(
                f"no batch from the data iterator within {self._timeout:.0f} s (the loop's "
                "data timeout): it is blocked, for example on a loader worker process that "
                "died while starting (see the log above for its traceback)"
            ) from None
        if item is _END or isinstance(item, BaseException):
            self._queue.put(item)  # the thread has stopped: later calls see the same
            if item is _END:
                raise StopIteration
            raise item
        self._given += 1
        return item

    def close(self) -> bool:
        self._stop.set()
        if self.blocked:  # the thread is stuck inside the iterator: it cannot be joined
            return False
        if self._thread is not None:
            self._thread.join()
        return self._taken > self._given  # without a thread nothing is taken ahead
