"""The core's shared worker thread: :func:`in_parallel` runs the parts of a task on it and on the
caller's thread at once (numpy's loops and scipy's sparse kernels release the GIL). Used by the
transfer's right-hand sides and by the skinning. Made on first use; :func:`release_worker_threads`
ends it (the add-on's ``unregister`` leaves no thread of its own behind)."""
import os
import threading
from concurrent.futures import ThreadPoolExecutor

#: threads a task is split over: the caller's and this many - 1 shared workers
THREADS = 2
_pool_lock = threading.Lock()
_pool_executor = None


def _pool():
    """The shared worker thread(s) (made on first use)."""
    global _pool_executor
    with _pool_lock:
        if _pool_executor is None:
            _pool_executor = ThreadPoolExecutor(max_workers=THREADS - 1,
                                                thread_name_prefix="deformation-transfer-rhs")
        return _pool_executor


def release_worker_threads():
    """End the shared worker thread(s), if made; the next :func:`in_parallel` makes them again."""
    global _pool_executor
    with _pool_lock:
        pool, _pool_executor = _pool_executor, None
    if pool is not None:
        pool.shutdown(wait=True)


def in_parallel(task, parts, threads=True):
    """``task(i)`` for i in range(parts): all but the last on the shared worker thread(s) when
    ``threads`` (and the machine has more than one CPU), the last on this thread; waits for all
    and re-raises the first error. Not for tasks that call it again from a worker (they would
    wait on a queue the worker itself must drain)."""
    if not threads or parts < 2 or (os.cpu_count() or 1) < 2:
        for i in range(parts):
            task(i)
        return
    futures = [_pool().submit(task, i) for i in range(parts - 1)]
    try:
        task(parts - 1)
    finally:
        for f in futures:
            f.result()
