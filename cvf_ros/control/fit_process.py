"""
Fits in a process of their own, for a node that must keep answering while one runs.

A fit is mostly Python between numpy calls; in a node's process it shares the interpreter lock
with the executor's threads. Niced (as the trainer is, so that a control loop on the same
machine keeps its rate), every hand-over of the lock to a callback of a pose stream waits
for that thread to be scheduled, and the fit takes several times as long as alone
(docs/speed.md). In its own process the fit has the lock to itself, and the node's threads
only forward messages.

:class:`FitServer` keeps one such process (started on first use, from a fork server, so that it
has no thread of the node) and sends it one fit at a time over a pipe: the estimator's settings,
the demonstrations and their dims in; progress lines while it runs; the fitted field, its pose
space and its state demonstrations back (pickled: the process is our own child, not a file from
elsewhere). The process keeps its stage-2 worker pool between fits. :meth:`FitServer.fit`
raises what the fit raised (ValueError, SolverError) with its message, RetrainCancelled-like
exceptions from the progress callback after stopping the process, and RuntimeError when the
process died.
"""

import multiprocessing
import signal
import threading
from typing import Callable, Optional

POLL_S = 0.1      # how often a waiting fit checks for its process's death


def _serve(connection) -> None:
    """Serve as the fit process: answer requests until the pipe closes or says stop."""
    from cvf_ros.blas_threads import limit_blas_threads
    from cvf_ros.learning.workers import shutdown_workers

    limit_blas_threads()
    # A stopped fit ends with SIGTERM; either way the worker pool is shut down on the way out
    # (a multiprocessing child skips atexit, and its workers would outlive it).
    signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        _answer(connection)
    finally:
        shutdown_workers()


def _exit_on_signal(_signum, _frame):
    raise SystemExit(0)


def _answer(connection) -> None:
    from cvf_ros.learning.cone_program import SolverError
    from cvf_ros.learning.field import ContractingVectorField
    from cvf_ros.learning.pose_space import fit_pose_field

    while True:
        try:
            request = connection.recv()
        except (EOFError, OSError):     # the node is gone
            return
        if request is None:
            return
        if request[0] == 'warm':      # start the stage-2 workers ahead of a fit in 3-D or more
            if len(request[1]) >= 3:
                from cvf_ros.learning.workers import start_workers
                start_workers()
            continue
        _, settings, demos, dims = request
        try:
            field = ContractingVectorField(
                progress=lambda message: connection.send(('progress', message)), **settings)
            field, space, states = fit_pose_field(field, demos, dims)
            field.progress = None
            connection.send(('done', (field, space, states)))
        except (ValueError, SolverError) as error:
            connection.send(('error', (type(error).__name__, str(error),
                                       getattr(error, 'status', None))))
        except Exception as error:      # reported as an unexpected failure
            connection.send(('failed', (type(error).__name__, str(error), None)))


class FitServer:
    """One fit process, used by one caller thread at a time; see the module docstring."""

    def __init__(self):
        self._process = None
        self._connection = None
        self._lock = threading.Lock()

    def _start(self) -> None:
        from cvf_ros.learning.workers import main_module_hidden, PRELOAD
        methods = multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context('forkserver' if 'forkserver' in methods
                                              else 'spawn')
        if 'forkserver' in methods:
            context.set_forkserver_preload(PRELOAD + ['cvf_ros.learning.field'])
        ours, theirs = context.Pipe()
        process = context.Process(target=_serve, args=(theirs,), name='cvf-fit',
                                  daemon=False)
        with main_module_hidden():
            process.start()
        theirs.close()
        self._process, self._connection = process, ours

    def start_soon(self, dims) -> None:
        """
        Start the process (and, for ``dims`` of 3 or more axes, its workers) in the background.

        A first fit then finds them running instead of waiting for their imports.
        """
        def start():
            with self._lock:
                try:
                    if self._process is None:
                        self._start()
                    self._connection.send(('warm', list(dims)))
                except (OSError, BrokenPipeError):   # the first fit starts it again
                    self._stop(terminate=True)
        threading.Thread(target=start, name='cvf-fit-start', daemon=True).start()

    def fit(self, settings: dict, demos: list, dims,
            progress: Optional[Callable[[str], None]] = None,
            check: Optional[Callable[[], None]] = None) -> tuple:
        """
        Fit ``fit_pose_field(ContractingVectorField(**settings), demos, dims)`` in the process.

        :param progress: called here with each progress line.
        :param check: called every ``POLL_S`` while the fit runs. An exception raised by
            either stops the process (a new one serves the next fit) and is raised.
        :returns: ``(field, space, states)``.
        """
        from cvf_ros.learning.cone_program import SolverError
        with self._lock:
            if self._process is None or not self._process.is_alive():
                self._start()
            try:
                self._connection.send(('fit', settings, demos, list(dims)))
                while True:
                    if check is not None:
                        check()
                    if not self._connection.poll(POLL_S):
                        if not self._process.is_alive():
                            raise EOFError
                        continue
                    kind, payload = self._connection.recv()
                    if kind == 'progress':
                        if progress is not None:
                            progress(payload)
                        continue
                    if kind == 'done':
                        return payload
                    name, message, status = payload
                    if kind == 'error' and name == 'SolverError':
                        raise SolverError(message, status)
                    if kind == 'error':
                        raise ValueError(message)
                    raise RuntimeError(f'{name}: {message}')
            except (EOFError, OSError, BrokenPipeError):
                code = self._process.exitcode
                self._stop(terminate=True)
                raise RuntimeError(f'the fit process ended (exit code {code})') from None
            except BaseException as error:
                if not isinstance(error, (ValueError, SolverError, RuntimeError)):
                    self._stop(terminate=True)   # a cancellation: the fit stops with it
                raise

    def _stop(self, terminate: bool) -> None:
        process, connection = self._process, self._connection
        self._process = self._connection = None
        if process is None:
            return
        try:
            if not terminate:
                connection.send(None)
        except (OSError, BrokenPipeError):
            pass
        connection.close()
        process.join(timeout=0 if terminate else 5.0)
        if process.is_alive():
            process.terminate()
            process.join(timeout=5.0)
        if process.is_alive():
            process.kill()
            process.join()

    def close(self) -> None:
        """Stop the process (a running fit is stopped too)."""
        self._stop(terminate=self._lock.locked())
