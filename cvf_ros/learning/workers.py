"""
The worker processes that fit the selection's candidates, started once and kept.

Only the standard library is imported here, so that a command can start the workers
(:func:`start_workers`) before it imports numpy, scipy and the solvers itself: the workers'
fork server imports those in parallel.
"""

import atexit
from concurrent.futures import ProcessPoolExecutor
import contextlib
import multiprocessing
import os
import sys
import threading
import time
import types
from typing import Optional


def usable_cpus() -> int:
    """
    Return how many CPUs this process may run on (affinity mask) that others leave idle.

    Busy CPUs are the 1-minute load average less this process and the pool's processes that
    its own queued work keeps busy (:func:`submit`): on a machine already running as many
    processes as it has CPUs, more workers only share the same CPUs (slower than one after the
    other, with the pickling on top). Right after a heavy command has ended that
    average still counts it for a minute, so where the number of processes running now is
    known (``/proc/stat``) and is lower, that is taken instead, unless this process is niced:
    a background job (the trainer's fits beside a running policy) keeps to the average, which
    also counts the periodic processes (a 500 Hz control loop) that a momentary read misses.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    try:
        busy = max(0, int(round(os.getloadavg()[0])) - 1)
    except (AttributeError, OSError):
        busy = 0
    running = None if _niced() else _running_now()
    if running is not None:
        busy = min(busy, running)
    # The pool's processes busy with this process's own queued work are not others' load:
    # work submitted meanwhile queues behind it on the same processes. An idle pool frees
    # nothing, so a niced process (the trainer beside a policy) still keeps to the load.
    return max(1, cpus - max(0, busy - _own_busy_workers()))


def _niced() -> bool:
    """Whether this process runs at a lower priority than the default (nice > 0)."""
    try:
        return os.getpriority(os.PRIO_PROCESS, 0) > 0
    except (AttributeError, OSError):
        return False


def _running_now(reads: int = 3) -> Optional[int]:
    """
    Runnable tasks besides the caller, or None without ``/proc/stat``.

    Its ``procs_running`` counts the reading thread too; the least of a few reads a
    millisecond apart, since a single read catches short-lived tasks as well.
    """
    counts = []
    for i in range(reads):
        try:
            with open('/proc/stat', 'rb') as stat:
                line = next((row for row in stat if row.startswith(b'procs_running ')), None)
        except OSError:
            return None
        if line is None:
            return None
        counts.append(max(0, int(line.split()[1]) - 1))
        if i + 1 < reads:
            time.sleep(0.001)
    return min(counts)


# What the fork server imports once for every process it forks.
PRELOAD = ['cvf_ros.learning.fitting', 'cvf_ros.learning.selection', 'clarabel', 'scs']

_POOL = {'executor': None, 'workers': 0}
_POOL_LOCK = threading.Lock()     # one thread at a time starts or replaces the pool
_QUEUED = set()                   # this process's futures on the pool not yet done (submit)


def _limit_worker_blas() -> None:
    """Worker initialiser: one BLAS thread, the workers themselves are the parallelism."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=1, user_api='blas')


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """
    Return the process-wide pool of ``workers`` processes, started on first use and kept.

    Its processes come from a fork server (``multiprocessing``'s 'forkserver'), which imports
    the fitting modules once: forked from a process with no other threads, unlike forking
    this one (a ROS node's executor threads, BLAS and solver thread pools), and without each
    worker importing numpy, scipy and the solvers again as 'spawn' would.
    """
    with _POOL_LOCK:
        return _started_pool(workers)


def _started_pool(workers: int) -> ProcessPoolExecutor:
    if _POOL['executor'] is None or _POOL['workers'] < workers:
        if _POOL['executor'] is not None:
            _POOL['executor'].shutdown(wait=False)
        methods = multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context('forkserver' if 'forkserver' in methods
                                              else 'spawn')
        if 'forkserver' in methods:
            context.set_forkserver_preload(PRELOAD)
        executor = ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                       initializer=_limit_worker_blas)
        with main_module_hidden():     # processes start on the first submissions
            for ready in [executor.submit(int) for _ in range(workers)]:
                ready.result()
        _POOL['executor'], _POOL['workers'] = executor, workers
    return _POOL['executor']


def submit(pool: ProcessPoolExecutor, fn, *args):
    """Return the pool's future of ``fn(*args)``, counted as this process's work until done."""
    future = pool.submit(fn, *args)
    _QUEUED.add(future)
    future.add_done_callback(_QUEUED.discard)
    return future


def _own_busy_workers() -> int:
    """Return how many of the pool's processes this process's queued work keeps busy."""
    with _POOL_LOCK:
        size = _POOL['workers'] if _POOL['executor'] is not None else 0
    return min(size, len(_QUEUED))


def start_workers(workers=None) -> Optional[threading.Thread]:
    """
    Start the stage-2 worker processes in the background, for a fit soon after.

    Their fork server imports the fitting modules (tenths of a second) while this process
    goes on (e.g. reads the demonstrations); a fit then finds them running. Nothing starts
    when fewer than two workers would be used.

    :returns: the thread starting them (None: nothing starts). Join it before the process
        exits: workers still starting when it does fail on its semaphores, which are gone.
    """
    if workers is None:
        workers = usable_cpus()
    if int(workers) < 2:
        return None

    def start():
        try:
            worker_pool(int(workers))
        except Exception:   # a fit that needs the pool tries again and says why
            pass
    thread = threading.Thread(target=start, name='cvf-workers', daemon=True)
    thread.start()
    return thread


@contextlib.contextmanager
def main_module_hidden():
    """
    Start processes without them importing this program's ``__main__`` module.

    'forkserver' and 'spawn' children import the parent's main script first (to unpickle
    objects defined there), which runs a script's unguarded top-level code again, a fit
    included. The workers only run this package's functions, so they are started with a
    main module that has no file.
    """
    main = sys.modules.get('__main__')
    sys.modules['__main__'] = types.ModuleType('__main__')
    try:
        yield
    finally:
        if main is not None:
            sys.modules['__main__'] = main


def shutdown_workers() -> None:
    """Stop the worker processes (they are started again when needed)."""
    # After a start in the background has finished: a process exiting while its workers are
    # still being started leaves them to fail on semaphores that are gone.
    with _POOL_LOCK:
        if _POOL['executor'] is not None:
            _POOL['executor'].shutdown(wait=True, cancel_futures=True)
        _POOL['executor'], _POOL['workers'] = None, 0


atexit.register(shutdown_workers)


def _forget_pool_in_child() -> None:
    # A forked child inherits the pool's objects but not its threads or processes: submitting
    # to it would wait forever. The child starts a pool of its own when it needs one.
    global _POOL_LOCK
    _POOL['executor'], _POOL['workers'] = None, 0
    _QUEUED.clear()
    _POOL_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_forget_pool_in_child)
