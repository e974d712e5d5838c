"""
Retrain benchmark: ``~/retrain`` on a 3-D bag while policy_node commands sim_node at 500 Hz.

``python -m cvf_ros.evaluation.retrain_benchmark [--bag BAG --topic T --dims x,y,z] [--repeats 3]
[--rate-hz 500] [--json OUT]`` first times ``cvf train`` on the bag as a whole process with
nothing else running (the baseline, ``--repeats`` times), then starts, each as its own process
over DDS (localhost), a ``sim_node``, a ``policy_node`` at ``rate_hz`` driving it with the model
that ``cvf train`` wrote, and a ``trainer_node`` (its defaults: niced) that loads the bag; it
calls ``~/retrain`` ``--repeats`` times, one after the other, and measures each answer's time
(request to response, here) and, on the ``cmd_vel`` stream during the retrains, the policy's
achieved rate and its command-period error ``|stamp[i+1] - stamp[i] - 1 / rate_hz|``.

Without ``--bag`` the bag is written from ``cvf_ros.evaluation.speed.pick_and_place()`` (4
minimum-jerk pick-to-place demonstrations, 1324 samples, as a ``PoseStamped`` stream). The
trainer's models go to another topic, so the policy keeps the model it started with. Prints a
table and one JSON line.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

from cvf_ros.evaluation.loop_benchmark import _emit, _start, client_node, percentiles, tear_down
import numpy as np

TOPIC = '/ee_pose'
WARM_UP_S = 2.0


def write_default_bag(path: str) -> str:
    """Write the pick-to-place demonstrations to a PoseStamped bag at ``path``."""
    from cvf_ros.data.bags import write_pose_bag
    from cvf_ros.evaluation.speed import pick_and_place
    write_pose_bag(path, TOPIC, pick_and_place(), dims=('x', 'y', 'z'), frame_id='world')
    return path


def cvf_train_seconds(bag: str, topic: str, dims: str, out: str, repeats: int) -> list:
    """Whole-process times (s) of ``cvf train`` on ``bag``, ``repeats`` runs."""
    seconds = []
    for _ in range(repeats):
        start = time.monotonic()
        done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'train', '--bag', bag,
                               '--topic', topic, '--dims', dims, '--out', out],
                              capture_output=True, text=True, timeout=600)
        seconds.append(time.monotonic() - start)
        if done.returncode != 0:
            raise RuntimeError(f'cvf train failed: {done.stderr[-2000:]}')
    return seconds


def run(bag: str = '', topic: str = TOPIC, dims: str = 'x,y,z', repeats: int = 3,
        rate_hz: float = 500.0, work_dir: str = '') -> dict:
    """Run the benchmark; return the figures (see the module docstring)."""
    from geometry_msgs.msg import TwistStamped
    from rclpy.qos import QoSProfile
    from std_srvs.srv import Trigger

    work = work_dir or tempfile.mkdtemp(prefix='cvf_retrain_benchmark_')
    bag = bag or write_default_bag(os.path.join(work, 'demos'))
    model = os.path.join(work, 'model.npz')
    baseline = cvf_train_seconds(bag, topic, dims, model, repeats)
    axes = '[' + ', '.join(f"'{d}'" for d in dims.split(',')) + ']'
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    logs = {name: open(os.path.join(work, f'{name}.log'), 'w')
            for name in ('sim', 'policy', 'trainer')}
    python = sys.executable
    processes = {
        'sim': _start([python, '-m', 'cvf_ros.nodes.sim_node', '--ros-args',
                       '-p', 'rate_hz:=200.0'], env, logs['sim']),
        'policy': _start([python, '-m', 'cvf_ros.nodes.policy_node', '--ros-args',
                          '-p', f'model_path:={model}', '-p', f'dims:={axes}',
                          '-p', f'rate_hz:={float(rate_hz)}'], env, logs['policy']),
        'trainer': _start([python, '-m', 'cvf_ros.nodes.trainer_node', '--ros-args',
                           '-p', f"bag_paths:=['{bag}']", '-p', f'bag_topic:={topic}',
                           '-p', f'dims:={axes}', '-r', 'model:=benchmark_trained_model'],
                          env, logs['trainer']),
    }
    context, node, executor = client_node('cvf_retrain_benchmark')
    stamps = []
    node.create_subscription(
        TwistStamped, 'cmd_vel', lambda msg: stamps.append(
            msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec),
        QoSProfile(depth=10000))
    client = node.create_client(Trigger, '/cvf_trainer/retrain')

    def spin_until(predicate, timeout):
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        return predicate()

    answers, windows = [], []
    try:
        if not spin_until(lambda: len(stamps) > 100 and client.service_is_ready(), 60.0):
            raise RuntimeError('no cmd_vel from the policy or no trainer; see ' + work)
        spin_until(lambda: False, WARM_UP_S)
        for _ in range(repeats):
            first = len(stamps)
            start = time.monotonic()
            future = client.call_async(Trigger.Request())
            if not spin_until(future.done, 600.0):
                raise RuntimeError('~/retrain did not answer within 600 s')
            answers.append(time.monotonic() - start)
            result = future.result()
            if not result.success:
                raise RuntimeError(f'~/retrain failed: {result.message}')
            windows.append((first, len(stamps)))
    finally:
        tear_down(processes, ('trainer', 'policy', 'sim'), (context, node, executor), logs)
    return _figures(baseline, answers, windows, np.array(stamps, dtype=float), rate_hz, work)


def _figures(baseline, answers, windows, stamps, rate_hz, work) -> dict:
    """Return the loop's rate and period error during the retrains, and the answer times."""
    periods, covered, ticks = [], 0.0, 0
    for first, last in windows:
        window = np.sort(stamps[first:last]) * 1e-9
        if len(window) > 1:
            periods.append(np.diff(window))
            covered += window[-1] - window[0]
            ticks += len(window) - 1
    periods = np.concatenate(periods) if periods else np.zeros(0)
    reference = float(np.median(baseline))
    return {'cvf_train_s': baseline, 'retrain_answer_s': answers,
            'ratio_to_cvf_train': [a / reference for a in answers],
            'rate_hz': rate_hz, 'achieved_rate_hz': ticks / covered if covered else 0.0,
            'period_error_ms': percentiles(np.abs(periods - 1.0 / rate_hz) * 1e3),
            'work_dir': work}


def report(figures: dict) -> str:
    """Format the figures as a small table."""
    base = np.median(figures['cvf_train_s'])
    lines = ['| figure | ours | baseline (same run) | ratio | target |',
             '|---|---|---|---|---|']
    for k, (answer, ratio) in enumerate(zip(figures['retrain_answer_s'],
                                            figures['ratio_to_cvf_train'])):
        lines.append(f'| ~/retrain {k + 1}, policy at {figures["rate_hz"]:g} Hz and sim '
                     f'running | {answer:.2f} s | cvf train alone (median of '
                     f'{len(figures["cvf_train_s"])}) {base:.2f} s | {ratio:.2f}x | <= 1.5x |')
    p = figures['period_error_ms']
    lines.append(f'| policy rate during the retrains | {figures["achieved_rate_hz"]:.1f} Hz '
                 f'| rate_hz {figures["rate_hz"]:g} | '
                 f'{100 * figures["achieved_rate_hz"] / figures["rate_hz"]:.1f} % | >= 99 % |')
    lines.append(f'| command-period error during the retrains | p50 {p["p50"]:.3f} ms, p99 '
                 f'{p["p99"]:.3f} ms, max {p["max"]:.1f} ms | | | p99 <= 1 ms |')
    return '\n'.join(lines)


def main(argv=None) -> int:
    """Command line: run the benchmark, print its table and JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--bag', default='', help='rosbag2 of demonstrations (default: the '
                        'generated pick-to-place)')
    parser.add_argument('--topic', default=TOPIC, help='its topic')
    parser.add_argument('--dims', default='x,y,z', help='axes learned')
    parser.add_argument('--repeats', type=int, default=3, help='cvf train runs and retrains')
    parser.add_argument('--rate-hz', type=float, default=500.0, help='policy rate_hz')
    parser.add_argument('--json', default='', help='also write the figures to this file')
    args, _ros_args = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    figures = run(args.bag, args.topic, args.dims, args.repeats, args.rate_hz)
    return _emit(report(figures), figures, args.json)


if __name__ == '__main__':
    raise SystemExit(main())
