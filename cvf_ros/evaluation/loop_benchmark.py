"""
Control-loop benchmark: policy_node at 1 kHz fed 1 kHz poses while another process retrains.

``python -m cvf_ros.evaluation.loop_benchmark [--duration 10] [--rate-hz 1000] [--flood-hz 1000]
[--no-retrain] [--trainer-niceness N] [--oversize] [--json OUT]`` starts, each as its own
process over DDS
(localhost): a ``policy_node`` at ``rate_hz`` serving a small 2-D field, a ``trainer_node``
that this process asks to ``~/retrain`` again and again (default settings, chosen from the
data, so each retrain is a full model selection), and a flooder publishing poses at
``flood_hz`` (1 kHz: a 1 kHz robot's pose stream; 10 kHz is the stress run of
``test_ros_load.py``). It measures, on the ``cmd_vel`` stream:

- the achieved rate and the period error ``|stamp[i+1] - stamp[i] - 1 / rate_hz|`` (p50, p99,
  max), from the command stamps the policy writes at each tick;
- pose-to-command latency: pose ``k`` of the flood lies at ``x0 + k dx`` on a line, so the
  command ``f(x_k)`` tells which pose a tick used (the field is evaluated here at every ``x_k``
  and matched to within 1e-9 m/s); latency is the stamp of the first command computed from a
  pose minus that pose's send time (pose in -> command out, p50/p99), and that command's
  arrival here minus the same send time (end to end, three processes).

``--oversize`` instead compares, in one run, the loop with no model traffic (the baseline),
under a flood of oversize messages on ``model`` (``--model-flood-hz``, default 10 kHz asked, of
``--model-flood-bytes``) refused by ``max_model_bytes`` from their length, and under the same
flood with ``max_model_bytes`` raised above the message size, so that every message is
deserialized and decoded before it is refused: the achieved rate and the period error of each.

Before any node starts, a lone busy loop runs for ``--probe`` seconds (default 5) and reports
the gaps in its own clock readings longer than 1 ms: the baseline of this run, what the machine
(a shared VM: its scheduler preempts whole vCPUs for tens of ms) does to a process that does
nothing but read the clock. A p99 latency can be no better than these gaps allow.

The limits are set out of the way (speed 100 m/s, acceleration 1e6 m/s^2) so that each command
is exactly the field at the pose it used. Prints a table and one JSON line.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

X0 = np.array([-0.1, 0.05])
DX = np.array([0.0, -1e-6])            # m per flood pose: 0.1 m over 100,000 poses
MATCH_TOLERANCE = 1e-9                 # m/s
WARM_UP_S = 1.5
FLOOD_SLEEP_S = 1e-4


def demonstrations(n_demos: int = 4, samples: int = 300):
    """Smooth 2-D motions to the origin in metres (a LASA-sized training set)."""
    from cvf_ros.learning.demonstrations import Demonstration
    times = np.linspace(0.0, 3.0, samples)
    demos = []
    for k in range(n_demos):
        angle = 2.6 + 0.35 * k
        start = 0.1 * np.array([np.cos(angle), np.sin(angle)])
        decay = np.exp(-1.6 * times)[:, None]
        bend = 0.03 * np.sin(np.pi * times / 3.0)[:, None] * np.array([[0.0, 1.0]])
        demos.append(Demonstration(start * decay + bend * decay, times, name=f'demo[{k}]'))
    return demos


def flood(flood_hz: float, duration: float, out: str) -> int:
    """Publish poses x0 + k dx at flood_hz for duration s; save their send times (ns)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    rclpy.init()
    node = rclpy.create_node('cvf_pose_flood')
    pub = node.create_publisher(PoseStamped, 'pose', qos_profile_sensor_data)
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    count = int(flood_hz * duration)
    sent = np.zeros(count, dtype=np.int64)
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.orientation.w = 1.0
    start = time.monotonic()
    k = 0
    while k < count:
        # Every pose that is due, then a short sleep: a steady flood without spinning a core.
        due = min(int((time.monotonic() - start) * flood_hz) + 1, count)
        while k < due:
            x = X0 + k * DX
            msg.pose.position.x, msg.pose.position.y = float(x[0]), float(x[1])
            now = time.time_ns()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
            pub.publish(msg)
            sent[k] = now
            k += 1
        time.sleep(FLOOD_SLEEP_S)
    np.save(out, sent)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def model_flood(flood_hz: float, duration: float, size: int, out: str) -> int:
    """Publish random ``size``-byte messages on ``model`` at flood_hz for duration s."""
    import array
    import rclpy
    from cvf_ros.nodes.runtime import model_qos
    from std_msgs.msg import UInt8MultiArray
    rclpy.init()
    node = rclpy.create_node('cvf_model_flood')
    pub = node.create_publisher(UInt8MultiArray, 'model', model_qos())
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    rng = np.random.default_rng(0)
    messages = [UInt8MultiArray(data=array.array('B', rng.bytes(size))) for _ in range(4)]
    start = time.monotonic()
    sent = 0
    while time.monotonic() - start < duration:
        due = int((time.monotonic() - start) * flood_hz) + 1
        while sent < due and time.monotonic() - start < duration:
            pub.publish(messages[sent % len(messages)])
            sent += 1
        time.sleep(FLOOD_SLEEP_S)
    with open(out, 'w') as handle:
        json.dump({'sent': sent, 'seconds': time.monotonic() - start}, handle)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _start(args, env, log):
    return subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT)


def _stop(process) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def client_node(name: str) -> tuple:
    """Return ``(context, node, executor)``: a node of its own context, for a benchmark."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    return context, node, executor


def tear_down(processes: dict, order, client: tuple, logs: dict) -> None:
    """Stop the node processes (in ``order``), the client node of :func:`client_node`, logs."""
    import rclpy
    for name in order:
        if name in processes:
            _stop(processes[name])
    context, node, executor = client
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()
    rclpy.try_shutdown(context=context)
    for log in logs.values():
        log.close()


def machine_stalls(seconds: float) -> dict:
    """
    Gaps > 1 ms between consecutive clock readings of a busy loop, over ``seconds``.

    Returns their count, the share of the time they cover and the largest (ms): what any
    process on this machine loses, whatever it does.
    """
    gaps = []
    start = last = time.perf_counter()
    while last - start < seconds:
        now = time.perf_counter()
        if now - last > 1e-3:
            gaps.append(now - last)
        last = now
    total = last - start
    gaps = np.asarray(gaps)
    return {'seconds': total, 'gaps_over_1ms': int(gaps.size),
            'stalled_fraction': float(gaps.sum() / total),
            'max_gap_ms': float(gaps.max() * 1e3) if gaps.size else 0.0}


def percentiles(values) -> dict:
    """Return p50, p99 and max of ``values`` (NaN when empty)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {'p50': float('nan'), 'p99': float('nan'), 'max': float('nan')}
    return {'p50': float(np.percentile(values, 50)), 'p99': float(np.percentile(values, 99)),
            'max': float(values.max())}


def _policy_model(work: str) -> tuple:
    """Fit and save the policy's model; return ``(field, model path, bag of its demos)``."""
    from cvf_ros.data.bags import write_path_bag
    from cvf_ros.learning.field import ContractingVectorField

    demos = demonstrations()
    field = ContractingVectorField(kernel='curl_free', n_features=200, bandwidth=0.3,
                                   regularization=1e-4).fit(demos)
    field.annotations.update(dims=['x', 'y'], frame_id='world')
    model_path = os.path.join(work, 'policy_model.npz')
    field.save(model_path)
    bag = os.path.join(work, 'demos')
    if not os.path.exists(bag):
        write_path_bag(bag, '/demonstrations', demos, dims=('x', 'y'))
    return field, model_path, bag


def _start_nodes(model_path: str, bag: str, rate_hz: float, retrain: bool,
                 trainer_niceness: int, max_model_bytes: int, env: dict, logs: dict) -> dict:
    """Start ``policy_node`` (and ``trainer_node`` with ``retrain``); return the processes."""
    python = sys.executable
    processes = {
        'policy': _start([python, '-m', 'cvf_ros.nodes.policy_node', '--ros-args',
                          '-p', f'model_path:={model_path}', '-p', "dims:=['x', 'y']",
                          '-p', f'rate_hz:={float(rate_hz)}', '-p', 'max_linear_speed:=100.0',
                          '-p', 'max_linear_accel:=1000000.0', '-p', 'pose_timeout:=0.5']
                         + (['-p', f'max_model_bytes:={int(max_model_bytes)}']
                            if max_model_bytes else []),
                         env, logs['policy']),
    }
    if retrain:
        processes['trainer'] = _start(
            [python, '-m', 'cvf_ros.nodes.trainer_node', '--ros-args',
             '-p', f"bag_paths:=['{bag}']", '-p', "dims:=['x', 'y']",
             # Its models go elsewhere: a swap would stop commands matching their poses.
             '-r', 'model:=benchmark_trained_model']
            + (['-p', f'niceness:={int(trainer_niceness)}'] if trainer_niceness >= 0 else []),
            env, logs['trainer'])
    return processes


class _Retrains:
    """``~/retrain`` called again as soon as each answer comes, with counts and busy time."""

    def __init__(self, node):
        from std_srvs.srv import Trigger

        self.request = Trigger.Request()
        self.client = node.create_client(Trigger, '/cvf_trainer/retrain')
        self.future, self.since = None, 0.0
        self.started = self.done = self.failed = 0
        self.busy_s = 0.0

    def poll(self) -> None:
        """Count a finished call and start the next; nothing while one runs."""
        if self.future is not None and not self.future.done():
            return
        if self.future is not None:
            answer = self.future.result()
            if answer is not None and answer.success:
                self.done += 1
            else:
                self.failed += 1
            self.busy_s += time.monotonic() - self.since
        self.future = self.client.call_async(self.request)
        self.started += 1
        self.since = time.monotonic()

    def finish(self) -> None:
        """Count the time of a call still running at the end."""
        if self.future is not None and not self.future.done():
            self.busy_s += time.monotonic() - self.since


def _drive(processes: dict, env: dict, logs: dict, work: str, spin_until, executor,
           retrains, duration: float, flood_hz: float, model_flood_hz: float,
           model_flood_bytes: int) -> tuple:
    """
    Run the pose flood (and the model flood) to its end, retraining meanwhile.

    Returns ``(stamps sent (N,) ns, model flood figures or None, flood seconds)``.
    """
    python = sys.executable
    flood_out = os.path.join(work, 'flood_sent.npy')
    processes['flood'] = _start([python, '-m', 'cvf_ros.evaluation.loop_benchmark', '--flood',
                                 '--flood-hz', str(flood_hz), '--duration', str(duration),
                                 '--out', flood_out], env, logs['flood'])
    model_flood_out = os.path.join(work, 'model_flood.json')
    if model_flood_hz > 0:
        processes['model_flood'] = _start(
            [python, '-m', 'cvf_ros.evaluation.loop_benchmark', '--model-flood',
             '--model-flood-hz', str(model_flood_hz), '--model-flood-bytes',
             str(model_flood_bytes), '--duration', str(duration), '--out',
             model_flood_out], env, logs['model_flood'])
    started = time.monotonic()
    while processes['flood'].poll() is None and time.monotonic() - started < duration + 60:
        if retrains is not None:
            retrains.poll()
        executor.spin_once(timeout_sec=0.005)
    flood_s = time.monotonic() - started
    if retrains is not None:
        retrains.finish()
    spin_until(lambda: False, 0.3)   # commands still in flight
    if processes['flood'].returncode != 0:
        raise RuntimeError('the pose flood failed; see ' + logs['flood'].name)
    model_flood_figures = None
    if model_flood_hz > 0:
        processes['model_flood'].wait(30)
        with open(model_flood_out) as handle:
            model_flood_figures = json.load(handle)
    return np.load(flood_out), model_flood_figures, flood_s


def _command_figures(received: list, sent: np.ndarray, tree, rate_hz: float) -> dict:
    """
    Rate, period error and latency figures of the commands ``received`` during the flood.

    ``received``: (receipt ns, stamp ns, vx, vy) per command; ``sent`` (N,) the poses' stamps
    (ns), ``tree`` a k-d tree of the velocity each pose should produce (its index matches).
    """
    data = np.array(received, dtype=float).reshape(-1, 4)
    data = data[np.argsort(data[:, 1], kind='stable')]
    flood_start, flood_end = sent[0], sent[-1]
    window = data[(data[:, 1] >= flood_start + WARM_UP_S * 1e9) & (data[:, 1] <= flood_end)]
    stamps = window[:, 1]
    periods = np.diff(stamps) * 1e-9
    achieved = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9) if len(stamps) > 1 else 0.0
    distance, index = tree.query(window[:, 2:4])
    matched = distance <= MATCH_TOLERANCE
    # A pose used by several ticks (a slow flood) counts once, with the first command from it.
    used, first = np.unique(index[matched], return_index=True)
    commands_used = window[matched][first]
    to_command = (commands_used[:, 1] - sent[used]) * 1e-6     # ms
    to_arrival = (commands_used[:, 0] - sent[used]) * 1e-6
    return {
        'achieved_rate_hz': achieved, 'commands': int(len(stamps)),
        'finite': bool(np.isfinite(data[:, 2:4]).all()),
        'period_error_ms': percentiles(np.abs(periods - 1.0 / rate_hz) * 1e3),
        'late_ticks_over_1ms': int(np.count_nonzero(periods > 1e-3 + 1.0 / rate_hz)),
        'pose_to_command_ms': percentiles(to_command),
        'pose_to_arrival_ms': percentiles(to_arrival),
        'matched_commands': int(np.count_nonzero(matched)), 'poses_used': int(len(used)),
        'flood_achieved_hz': (len(sent) - 1) / ((flood_end - flood_start) * 1e-9)}


def run(duration: float = 10.0, rate_hz: float = 1000.0, flood_hz: float = 1000.0,
        retrain: bool = True, work_dir: str = '', trainer_niceness: int = -1,
        probe: float = 5.0, model_flood_hz: float = 0.0, model_flood_bytes: int = 0,
        max_model_bytes: int = 0) -> dict:
    """Run the benchmark; return the figures (see the module docstring)."""
    from geometry_msgs.msg import TwistStamped
    from rclpy.qos import QoSProfile
    from scipy.spatial import cKDTree

    stalls = machine_stalls(probe) if probe > 0 else None
    work = work_dir or tempfile.mkdtemp(prefix='cvf_loop_benchmark_')
    field, model_path, bag = _policy_model(work)
    count = int(flood_hz * duration)
    tree = cKDTree(field(X0[None, :] + np.arange(count)[:, None] * DX[None, :]))

    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    logs = {name: open(os.path.join(work, f'{name}.log'), 'w')
            for name in ('policy', 'trainer', 'flood', 'model_flood')}
    processes = _start_nodes(model_path, bag, rate_hz, retrain, trainer_niceness,
                             max_model_bytes, env, logs)
    context, node, executor = client_node('cvf_loop_benchmark')
    received = []

    def on_command(msg):
        received.append((time.time_ns(), msg.header.stamp.sec * 1_000_000_000
                         + msg.header.stamp.nanosec, msg.twist.linear.x, msg.twist.linear.y))

    node.create_subscription(TwistStamped, 'cmd_vel', on_command, QoSProfile(depth=10000))
    retrains = _Retrains(node) if retrain else None

    def spin_until(predicate, timeout):
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        return predicate()

    try:
        if not spin_until(lambda: len(received) > 100, 30.0):
            raise RuntimeError('no cmd_vel from the policy')
        if retrain and not spin_until(retrains.client.service_is_ready, 30.0):
            raise RuntimeError('the trainer did not come up')
        sent, model_flood_figures, flood_s = _drive(
            processes, env, logs, work, spin_until, executor, retrains, duration, flood_hz,
            model_flood_hz, model_flood_bytes)
    finally:
        tear_down(processes, ('model_flood', 'flood', 'trainer', 'policy'),
                  (context, node, executor), logs)

    figures = {'rate_hz': rate_hz, 'duration_s': duration}
    figures.update(_command_figures(received, sent, tree, rate_hz))
    figures.update({
        'flood_hz': flood_hz,
        'retrains_started': retrains.started if retrain else 0,
        'retrains_completed': retrains.done if retrain else 0,
        'retrains_failed': retrains.failed if retrain else 0,
        'retrain_busy_fraction': retrains.busy_s / flood_s if retrain else 0.0,
        'machine_stalls': stalls, 'work_dir': work,
        'model_flood': None if model_flood_figures is None else {
            'asked_hz': model_flood_hz, 'bytes': model_flood_bytes,
            'max_model_bytes': max_model_bytes,
            'sent_hz': model_flood_figures['sent'] / model_flood_figures['seconds'],
            'policy_refusals': _refusals(os.path.join(work, 'policy.log'))}})
    return figures


def _refusals(policy_log: str) -> dict:
    """Count the policy's model refusals in its log (throttled lines carry the rest's count)."""
    import re
    counts = {'oversize': 0, 'decoded': 0}
    with open(policy_log) as handle:
        for line in handle:
            kind = ('oversize' if 'refused a model message of' in line else
                    'decoded' if 'rejected model from the model topic' in line
                    or 'refused untrusted model' in line else None)
            if kind is not None:
                more = re.search(r'\((\d+) more refused', line)
                counts[kind] += 1 + (int(more.group(1)) if more else 0)
    return counts


def oversize(duration: float, rate_hz: float, flood_hz: float, model_flood_hz: float,
             size: int, probe: float) -> dict:
    """Run the loop without model traffic, then under the oversize flood, limit on and off."""
    limit = size // 2
    runs = {'baseline: no model messages': run(duration, rate_hz, flood_hz, retrain=False,
                                               probe=probe),
            f'flood, max_model_bytes {limit} (refused by length)': run(
                duration, rate_hz, flood_hz, retrain=False, probe=0.0,
                model_flood_hz=model_flood_hz, model_flood_bytes=size, max_model_bytes=limit),
            f'flood, max_model_bytes {4 * size} (decoded, then refused)': run(
                duration, rate_hz, flood_hz, retrain=False, probe=0.0,
                model_flood_hz=model_flood_hz, model_flood_bytes=size,
                max_model_bytes=4 * size)}
    return runs


def oversize_report(runs: dict) -> str:
    """Format the runs of :func:`oversize` as one table, the baseline first."""
    lines = [f'{"":<52} {"rate Hz":>9} {"p99 err ms":>11} {"max err ms":>11} '
             f'{"model msgs/s":>13} {"refused":>8}']
    for name, figures in runs.items():
        flood = figures['model_flood']
        refused = (sum(flood['policy_refusals'].values()) if flood else 0)
        lines.append(f'{name:<52} {figures["achieved_rate_hz"]:9.1f} '
                     f'{figures["period_error_ms"]["p99"]:11.3f} '
                     f'{figures["period_error_ms"]["max"]:11.3f} '
                     f'{(flood["sent_hz"] if flood else 0.0):13.0f} {refused:8d}')
    stalls = next(iter(runs.values())).get('machine_stalls')
    if stalls:
        lines.append(f'machine baseline, a lone busy loop for {stalls["seconds"]:.0f} s: '
                     f'{stalls["gaps_over_1ms"]} gaps > 1 ms, largest '
                     f'{stalls["max_gap_ms"]:.1f} ms')
    return '\n'.join(lines)


def report(figures: dict) -> str:
    """Format the figures as a small table."""
    lines = [f'policy_node at {figures["rate_hz"]:g} Hz for {figures["duration_s"]:g} s, pose '
             f'flood {figures["flood_achieved_hz"]:.0f} Hz (asked {figures["flood_hz"]:g}), '
             f'a retrain running {100 * figures["retrain_busy_fraction"]:.0f} % of the time '
             f'({figures["retrains_started"]} started, {figures["retrains_completed"]} '
             'completed)',
             f'  achieved rate          {figures["achieved_rate_hz"]:9.1f} Hz '
             f'({figures["commands"]} commands, {figures["late_ticks_over_1ms"]} periods '
             '> 1 ms late)']
    for key, title in (('period_error_ms', 'period error'),
                       ('pose_to_command_ms', 'pose -> command'),
                       ('pose_to_arrival_ms', 'pose -> command arrival')):
        p = figures[key]
        lines.append(f'  {title:<22} p50 {p["p50"]:7.3f} ms  p99 {p["p99"]:7.3f} ms  '
                     f'max {p["max"]:7.3f} ms')
    lines.append(f'  latency from {figures["matched_commands"]} commands matched to the '
                 f'{figures["poses_used"]} poses they used (first command per pose)')
    m = figures.get('machine_stalls')
    if m:
        lines.append(f'  baseline, a lone busy loop for {m["seconds"]:.0f} s before: '
                     f'{m["gaps_over_1ms"]} gaps > 1 ms, {100 * m["stalled_fraction"]:.2f} % of '
                     f'the time, largest {m["max_gap_ms"]:.1f} ms')
    return '\n'.join(lines)


def main(argv=None) -> int:
    """Command line: run the benchmark (or, with --flood, be the pose flooder)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--duration', type=float, default=10.0, help='seconds of flood')
    parser.add_argument('--rate-hz', type=float, default=1000.0, help='policy rate_hz')
    parser.add_argument('--flood-hz', type=float, default=1000.0, help='pose rate, Hz')
    parser.add_argument('--no-retrain', action='store_true', help='no concurrent retrain')
    parser.add_argument('--trainer-niceness', type=int, default=-1,
                        help="the trainer's niceness parameter (default: its own default)")
    parser.add_argument('--json', default='', help='also write the figures to this file')
    parser.add_argument('--probe', type=float, default=5.0,
                        help='seconds of the busy-loop baseline before the run (0: none)')
    parser.add_argument('--oversize', action='store_true',
                        help='compare the loop under an oversize model flood, limit on/off')
    parser.add_argument('--model-flood-hz', type=float, default=10000.0,
                        help='oversize model messages per second asked (--oversize)')
    parser.add_argument('--model-flood-bytes', type=int, default=200000,
                        help='size of each oversize model message (--oversize)')
    parser.add_argument('--model-flood', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--flood', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--out', default='', help=argparse.SUPPRESS)
    args, _ros_args = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    if args.flood:
        return flood(args.flood_hz, args.duration, args.out)
    if args.model_flood:
        return model_flood(args.model_flood_hz, args.duration, args.model_flood_bytes, args.out)
    if args.oversize:
        runs = oversize(args.duration, args.rate_hz, args.flood_hz, args.model_flood_hz,
                        args.model_flood_bytes, args.probe)
        return _emit(oversize_report(runs), runs, args.json)
    figures = run(args.duration, args.rate_hz, args.flood_hz, retrain=not args.no_retrain,
                  trainer_niceness=args.trainer_niceness, probe=args.probe)
    return _emit(report(figures), figures, args.json)


def _emit(table: str, figures, json_path: str) -> int:
    """Print the table and the figures as one JSON line; also write them to ``json_path``."""
    print(table)
    print(json.dumps(figures))
    if json_path:
        with open(json_path, 'w') as handle:
            json.dump(figures, handle, indent=2)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
