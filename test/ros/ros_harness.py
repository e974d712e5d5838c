"""
Test harness: node processes over real DDS, driven from an rclpy node in the test process.

Every test bed leases its own ROS_DOMAIN_ID (a lock file per id, so parallel test runs on one
machine never share a domain) and keeps discovery on localhost. Nodes run as separate processes
(``python -m cvf_ros.nodes.<module> --ros-args -p ...``) with their output in a log file that
is printed when a test fails.
"""

import fcntl
import os
import signal
import subprocess
import sys
import threading
import time

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LOCK_DIR = os.path.join('/tmp', 'cvf_ros_test_domains')
# Domain ids 0..101 map to ports that cannot collide with the ephemeral range on Linux.
DOMAIN_IDS = range(1, 102)
# A ROS 2 service is two topics: a client is "ready" once it has matched the server's request
# side, but the server may not have matched the client's response side yet, and a response
# sent in that window is dropped ("failed to send response (timeout)", ros2/rclc#390). Seen
# once here, on a retrain answered within 50 ms of the client becoming ready.
SERVICE_MATCH_GRACE = 0.3      # s


class DomainLease:
    """An exclusive ROS_DOMAIN_ID for as long as this object is open."""

    def __init__(self):
        os.makedirs(LOCK_DIR, exist_ok=True)
        start = os.getpid() % len(DOMAIN_IDS)
        for k in range(len(DOMAIN_IDS)):
            domain = DOMAIN_IDS[(start + k) % len(DOMAIN_IDS)]
            handle = open(os.path.join(LOCK_DIR, f'{domain}.lock'), 'w')
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.close()
                continue
            self.domain_id = domain
            self._handle = handle
            return
        raise RuntimeError('no free ROS_DOMAIN_ID for the test')

    def close(self) -> None:
        self._handle.close()


def ros_arg(value) -> str:
    """Format a Python value for ``-p name:=value`` (YAML), keeping its ROS type."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(ros_arg(v) for v in value) + ']'
    if isinstance(value, str):
        # Quoted: plain YAML reads y, n, on, off... as booleans.
        return "'" + value.replace("'", "''") + "'"
    return str(value)


class NodeProcess:
    """One node executable run as a child process, stopped with SIGINT."""

    def __init__(self, module: str, params: dict, env: dict, log_path: str, argv=None,
                 ros_args=()):
        self.name = module
        self.log_path = log_path
        self.killed = False   # set by kill9: its exit code -9 is then expected
        if argv is None:
            argv = [sys.executable, '-m', f'cvf_ros.nodes.{module}']
        args = list(argv) + ['--ros-args'] + list(ros_args)
        for name, value in params.items():
            args += ['-p', f'{name}:={ros_arg(value)}']
        self._log = open(log_path, 'w')
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     cwd=REPO)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        with open(self.log_path) as handle:
            return handle.read()

    def kill9(self) -> None:
        """SIGKILL the node, as a crash or power cut would end it (no clean-up runs)."""
        self.killed = True
        self.proc.kill()
        self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, wait; kill if it hangs. Return the exit code (None if it had to be killed)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                self._log.close()
                return None
        self._log.close()
        return self.proc.returncode


class TestBed:
    """A leased domain, the node processes of one test, and a driver node in this process."""

    __test__ = False   # not a pytest test class despite its name

    def __init__(self, log_dir: str):
        self.log_dir = log_dir
        self.lease = DomainLease()
        self.domain_id = self.lease.domain_id
        self.env = dict(os.environ)
        self.env.update({
            'ROS_DOMAIN_ID': str(self.domain_id),
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
            'PYTHONUNBUFFERED': '1',
            'RCUTILS_LOGGING_BUFFERED_STREAM': '0',
            'PYTHONPATH': os.pathsep.join(
                p for p in (REPO, os.environ.get('PYTHONPATH', '')) if p),
        })
        # The driver reads the discovery range from the environment at init.
        self._saved_env = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID',
                                                          'ROS_AUTOMATIC_DISCOVERY_RANGE')}
        os.environ['ROS_DOMAIN_ID'] = str(self.domain_id)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.node = rclpy.create_node('cvf_test_driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()
        self.processes = []

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:   # context shut down while spinning
            pass

    # -- processes -----------------------------------------------------------------------------

    def start(self, module: str, argv=None, env=None, ros_args=(), **params) -> NodeProcess:
        """Start ``cvf_ros.nodes.<module>`` with ROS parameters ``params``."""
        log = os.path.join(self.log_dir, f'{module}_{len(self.processes)}.log')
        merged = dict(self.env)
        merged.update(env or {})
        process = NodeProcess(module, params, merged, log, argv=argv, ros_args=ros_args)
        self.processes.append(process)
        return process

    def logs(self) -> str:
        return '\n'.join(f'----- {p.name} ({p.log_path}) -----\n{p.output()}'
                         for p in self.processes)

    # -- talking to the nodes ------------------------------------------------------------------

    def collect(self, msg_type, topic: str, qos=None, keep=100000):
        """Subscribe; return a list that fills with (monotonic receipt time, msg)."""
        received = []

        def on_message(msg):
            received.append((time.monotonic(), msg))
            if len(received) > keep:
                del received[:len(received) - keep]

        self.node.create_subscription(msg_type, topic, on_message,
                                      qos if qos is not None else QoSProfile(depth=1000))
        return received

    def publisher(self, msg_type, topic: str, qos=None):
        return self.node.create_publisher(msg_type, topic,
                                          qos if qos is not None else QoSProfile(depth=10))

    def wait_for(self, predicate, timeout: float, what: str, poll: float = 0.02):
        """Poll ``predicate`` until it returns something truthy; fail naming ``what``."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            for process in self.processes:
                if (not process.alive() and not process.killed
                        and process.proc.returncode not in (0, None)):
                    raise AssertionError(f'{process.name} exited with '
                                         f'{process.proc.returncode} while waiting for {what}')
            if time.monotonic() > deadline:
                raise AssertionError(f'timed out after {timeout} s waiting for {what}')
            time.sleep(poll)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = 30.0) -> None:
        self.wait_for(lambda: publisher.get_subscription_count() >= count, timeout,
                      f'{count} subscriber(s) on {publisher.topic_name}')

    def client(self, srv_type, name: str, timeout: float = 30.0):
        client = self.node.create_client(srv_type, name)
        self.wait_for(lambda: client.service_is_ready(), timeout, f'service {name}')
        time.sleep(SERVICE_MATCH_GRACE)
        return client

    def call(self, srv_type, name: str, request=None, timeout: float = 60.0, client=None):
        """Call a service and wait for the answer."""
        if client is None:
            client = self.client(srv_type, name)
        future = client.call_async(request if request is not None else srv_type.Request())
        self.wait_for(future.done, timeout, f'the answer of {name}')
        return future.result()

    def call_restarted(self, srv_type, name: str, request=None, timeout: float = 60.0,
                       attempt: float = 5.0, accept=lambda answer: True):
        """
        Call a service of a node that was just restarted after a kill -9, resending until heard.

        The killed process stays in DDS discovery for a while, so a client can look ready and
        send the request to the dead server only; each attempt waits ``attempt`` s. Returns
        the first answer that ``accept`` takes (a late earlier attempt may answer busy).
        """
        client = self.node.create_client(srv_type, name)
        deadline = time.monotonic() + timeout
        futures = []
        while time.monotonic() < deadline:
            if client.service_is_ready():
                futures.append(client.call_async(
                    request if request is not None else srv_type.Request()))
            until = time.monotonic() + attempt
            while time.monotonic() < until:
                for future in futures:
                    if future.done() and accept(future.result()):
                        return future.result()
                time.sleep(0.02)
        raise AssertionError(f'no answer from {name} within {timeout} s')

    def call_async(self, srv_type, name: str, request=None):
        client = self.client(srv_type, name)
        return client.call_async(request if request is not None else srv_type.Request())

    # -- teardown ------------------------------------------------------------------------------

    def stop_all(self) -> dict:
        """Stop every node process; return name -> exit code (None if it had to be killed)."""
        codes = {}
        for k, process in enumerate(self.processes):
            code = process.stop()
            codes[f'{process.name}_{k}'] = 0 if process.killed else code   # killed on purpose
        return codes

    def close(self) -> dict:
        codes = self.stop_all()
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._spinner.join(timeout=2.0)
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        self.lease.close()
        return codes


def recorded_poses(diagnostics, since: float) -> int:
    """
    Return the poses the trainer's recording holds, by its last ``/diagnostics`` status.

    Only a status stamped after ``since`` (wall-clock seconds, as ``time.time()``) counts, so
    that it was taken after the poses were sent; -1 while there is none, or no recording.

    :param diagnostics: what :meth:`TestBed.collect` gathers of DiagnosticArray.
    """
    for _, msg in reversed(list(diagnostics)):
        if msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec <= since:
            return -1
        for status in msg.status:
            if status.name == 'cvf_trainer: demonstrations and training':
                recording = {kv.key: kv.value for kv in status.values}['recording']
                return int(recording.split()[1]) if recording.startswith('yes, ') else -1
    return -1


def synthetic_demonstrations(scale: float = 0.1, n_demos: int = 3, samples: int = 200):
    """
    Smooth 2-D motions converging to the origin, in metres (``scale`` is the start radius).

    :returns: list of Demonstration, positions (samples, 2), times (samples,) over 3 s.
    """
    import numpy as np
    from cvf_ros.learning.demonstrations import Demonstration
    times = np.linspace(0.0, 3.0, samples)
    demos = []
    for k in range(n_demos):
        angle = 2.6 + 0.35 * k
        start = scale * np.array([np.cos(angle), np.sin(angle)])
        decay = np.exp(-1.6 * times)[:, None]
        bend = 0.3 * scale * np.sin(np.pi * times / 3.0)[:, None] * np.array([[0.0, 1.0]])
        demos.append(Demonstration(start * decay + bend * decay, times, name=f'synthetic[{k}]'))
    return demos


def fit_test_field(dims=('x', 'y'), frame_id='world', **settings):
    """Fit a small field on :func:`synthetic_demonstrations` with fixed (quick) settings."""
    from cvf_ros.learning.field import ContractingVectorField
    options = {'kernel': 'curl_free', 'n_features': 100, 'bandwidth': 0.5,
               'regularization': 1e-3, 'n_contraction_points': 100, 'seed': 0}
    options.update(settings)
    field = ContractingVectorField(**options).fit(synthetic_demonstrations())
    field.annotations['dims'] = list(dims)
    field.annotations['frame_id'] = frame_id
    return field
