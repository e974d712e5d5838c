"""Start-up and clean shut-down shared by the node executables."""

import faulthandler
import functools
import os
import signal
import sys
import threading
import time
from typing import Callable, Optional

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import (DurabilityPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions

SPIN_TIMEOUT_S = 0.2
# A backstop: whatever still hangs 5 s after the stop request (rclpy's destroy_node waits
# until no thread uses the node; interpreter exit joins non-daemon threads) gets every thread's
# stack reported and the process exits anyway. The state worth keeping is already on disk
# (models and demonstrations are written atomically).
TEARDOWN_TIMEOUT_S = 5.0


def run(make_node: Callable, make_executor: Optional[Callable] = None, args=None) -> int:
    """
    Create a node, spin it until SIGINT/SIGTERM, tear it down; return the exit code.

    :param make_node: ``() -> Node``; may raise SystemExit(code) for invalid parameters.
    :param make_executor: ``() -> Executor``, default a SingleThreadedExecutor.
    :param args: ROS command-line arguments, default ``sys.argv``.
    :returns: 0 after a requested shut-down, the SystemExit code of a refused start-up.
    """
    # A crash in native code (rclpy, DDS) then leaves every thread's Python stack in the log.
    faulthandler.enable(all_threads=True)
    # SIGINT and SIGTERM only set this flag, which the spinning thread reads between bounded
    # waits and then tears down by itself. rclpy's own handlers shut the context down from
    # rclpy's signal thread while the spinning thread destroys the executor's SIGINT guard
    # condition: 1 stop in about 120 segfaulted there (faulthandler:
    # SignalHandlerGuardCondition.destroy called from Executor.shutdown).
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    try:
        rclpy.init(args=sys.argv if args is None else args,
                   signal_handler_options=SignalHandlerOptions.NO)
    except Exception as error:   # e.g. a -p override rcl cannot parse
        print(f'cannot start: {error}', file=sys.stderr)
        return 2
    node = executor = None
    code = 0
    exit_code = [0]     # what the watchdog exits with, kept up to date below
    watchdog = threading.Thread(target=_exit_watchdog, daemon=True, name='exit_watchdog',
                                args=(rclpy.get_default_context(), stop, exit_code))
    watchdog.start()
    try:
        node = make_node()
        executor = make_executor() if make_executor is not None else SingleThreadedExecutor()
        executor.add_node(node)
        # Not executor.spin(): it waits with no timeout; a bounded wait re-checks the flag.
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # a stop before the handlers were in place, or the context shut down elsewhere
    except SystemExit as stop_code:
        code = stop_code.code if isinstance(stop_code.code, int) else 1
    finally:
        exit_code[0] = code
        stop.set()
        # The node's own threads first (the policy stops commanding), then the executor.
        close = getattr(node, 'close', None)
        if close is not None:
            close()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def _exit_watchdog(context, stop: threading.Event, exit_code: list) -> None:
    """Once a stop is requested (or the context is down), allow the process 5 s."""
    while context.ok() and not stop.is_set():
        time.sleep(0.5)
    time.sleep(TEARDOWN_TIMEOUT_S)
    print(f'shut-down did not finish within {TEARDOWN_TIMEOUT_S:g} s of the stop request; '
          'the threads were:', file=sys.stderr, flush=True)
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    sys.stderr.flush()
    os._exit(exit_code[0])


def lower_priority(niceness: int) -> int:
    """
    Raise the nice value of every thread of this process by ``niceness``; return how many.

    On Linux nice values are per thread and a new thread inherits its creator's, so the
    existing threads (BLAS pool, DDS, watchdog) are set one by one, and the listing is
    repeated until it shows no thread not yet set (a thread may be started meanwhile by one
    not yet set). A thread that ends meanwhile is skipped.
    """
    if niceness <= 0:
        return 0
    target = min(19, os.getpriority(os.PRIO_PROCESS, 0) + int(niceness))
    done = set()
    for _ in range(10):
        try:
            tids = {int(tid) for tid in os.listdir('/proc/self/task')} - done
        except OSError:          # no /proc: this thread only
            tids = {0} - done
        if not tids:
            break
        for tid in tids:
            try:
                if os.getpriority(os.PRIO_PROCESS, tid) < target:
                    os.setpriority(os.PRIO_PROCESS, tid, target)
            except OSError:
                pass
        done |= tids
    return len(done)


def event_executor_or_default(context=None):
    """
    Return rclpy's EventsExecutor where this rclpy has it, else a SingleThreadedExecutor.

    The EventsExecutor waits and dispatches in C++, so a pose reaches its callback without a
    pass of rclpy's Python wait-set loop holding the GIL the command thread needs (measured by
    ``cvf_ros.evaluation.loop_benchmark``, docs/speed.md).
    """
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)


def pose_qos(depth: int) -> QoSProfile:
    """Return the QoS of a ``pose`` subscription: sensor data (best effort, any publisher)."""
    return QoSProfile(depth=depth, reliability=qos_profile_sensor_data.reliability,
                      durability=qos_profile_sensor_data.durability)


def model_qos() -> QoSProfile:
    """Return the QoS of the ``model`` topic, both ends: reliable, transient local, depth 1."""
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def guarded(callback: Callable) -> Callable:
    """
    Wrap a subscription or service callback of a node so that no exception escapes it.

    An exception escaping a callback ends ``executor.spin()`` and with it the node, so a bug
    triggered by one odd message would stop the robot. Expected problems (ValueError from the
    conversions) are handled inside the callbacks; this catches the rest, logs it (throttled)
    and, for a service, answers ``success=False`` with the reason.
    """
    @functools.wraps(callback)
    def wrapper(*args):
        try:
            return callback(*args)
        except Exception as error:
            node = getattr(callback, '__self__', None)
            message = f'{callback.__name__} failed: {type(error).__name__}: {error}'
            if node is not None:
                node.get_logger().error(message, throttle_duration_sec=2.0)
            if len(args) == 2 and hasattr(args[1], 'success'):   # (request, response)
                response = args[1]
                response.success = False
                if hasattr(response, 'message'):
                    response.message = message
                return response
            return None
    return wrapper
