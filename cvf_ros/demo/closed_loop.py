"""
The closed-loop demo: demonstrations -> trainer_node -> policy_node drives sim_node.

Starts the three nodes as separate processes (real DDS, localhost discovery), publishes the
training demonstrations as ``nav_msgs/Path``, calls ``~/retrain``, and lets the policy drive the
simulated end effector from a held-out demonstration's start (a start it never saw) to the
goal, printing the distance as it goes; then runs the policy's own controller
(``cvf_ros.control``) in-process from the same start with exact poses, so the DDS run can be
compared with what the controller alone does. Writes ``out/closed_loop.png`` (demonstrations,
field, the path the end effector took). Exit status 0 only if the end effector ended within
``REACH_TOLERANCE`` of the goal (and, with ``--pose``, within ``REACH_ANGLE`` of its
orientation).

By default the motion is LASA Angle (2-D, scaled to metres, demonstrations 0-3, held-out start
``--start-demo``); ``--pose`` runs the 6-D pick-to-place instead (position and a 90 degree
wrist turn, :mod:`cvf_ros.evaluation.pick_place_pose`), with the tool's frame drawn along the
path.
"""

import argparse
from dataclasses import dataclass
import math
import os
import signal
import subprocess
import sys
import threading
import time
from typing import List

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from std_srvs.srv import Trigger

MM = 1e-3                       # LASA is in millimetres; the robot in metres
REACH_TOLERANCE = 2e-3          # m
REACH_ANGLE = math.radians(1.0)
SHAPE = 'Angle'
POLICY_RATE_HZ = 500.0
POSE_DIMS = ['x', 'y', 'z', 'rx', 'ry', 'rz']


@dataclass(frozen=True)
class Scenario:
    """
    One motion of the demo.

    :param name: what it is, for the log.
    :param dims: the axes learned and commanded.
    :param train: the Demonstrations sent to the trainer (positions on the position axes, m;
        orientations with orientation axes).
    :param held_out: the demonstration whose start the end effector starts from.
    """

    name: str
    dims: List[str]
    train: list
    held_out: object

    @property
    def orientation(self) -> bool:
        """Return True when the motion includes the orientation."""
        return self.dims[-3:] == POSE_DIMS[-3:]


def lasa_scenario(start_demo: int) -> Scenario:
    """Return LASA Angle in metres: demonstrations 0-3, held-out ``start_demo``."""
    from cvf_ros.data.lasa import load_lasa
    from cvf_ros.learning.demonstrations import Demonstration
    demos = [Demonstration(d.positions * MM, d.times, d.velocities * MM, d.name)
             for d in load_lasa(SHAPE)]
    return Scenario(f'LASA {SHAPE}', ['x', 'y'], demos[:4], demos[start_demo])


def pose_scenario() -> Scenario:
    """
    Return the 6-D pick-to-place (lift, seed 0): four demonstrations and the held-out one.

    Its motion accelerates faster than the policy's default limit (docs/orientation.md): the
    policy serves it slower, on the demonstrated path.
    """
    from cvf_ros.evaluation.pick_place_pose import make_pose_variant
    train, held_out = make_pose_variant('lift', 0)
    return Scenario('6-D pick-to-place with a wrist turn', POSE_DIMS, train, held_out)


def start_node(module: str, params: dict, log_dir: str) -> subprocess.Popen:
    args = [sys.executable, '-m', f'cvf_ros.nodes.{module}', '--ros-args']
    for name, value in params.items():
        args += ['-p', f'{name}:={value}']
    log = open(os.path.join(log_dir, f'{module}.log'), 'w')
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)


def run_controller_offline(field, scenario: Scenario, timeout: float):
    """
    Run the policy's controller, with the policy node's defaults, on a kinematic end effector.

    :param field: the model the policy node serves.
    :param scenario: the motion; the start is its held-out demonstration's.
    :param timeout: s to run at most.
    :returns: (K, k) positions, one per command period, until the demo's stopping distance;
        with orientation ``(positions, orientations (K, 4))``.
    """
    from cvf_ros.control.admission import ModelSlot
    from cvf_ros.control.policy import NODE_DEFAULTS, PolicyController, served_limits, simulate
    params = dict(NODE_DEFAULTS, rate_hz=POLICY_RATE_HZ)
    models = ModelSlot(scenario.dims)
    models.install(field, 'the trained model')
    limits = served_limits(field.annotations, params, scenario.orientation)[0]
    controller = PolicyController(models, limits)
    held_out = scenario.held_out
    return simulate(controller, held_out.positions[0], timeout,
                    stop_within=REACH_TOLERANCE * 0.5,
                    orientation0=held_out.orientations[0] if scenario.orientation else None)


def start_nodes(scenario: Scenario, model_path: str, out: str) -> list:
    """Start trainer, policy and sim on the scenario's axes, the sim at the held-out start."""
    dims = '[' + ','.join(f"'{d}'" for d in scenario.dims) + ']'
    start = np.zeros(3)
    start[:len(scenario.held_out.positions[0])] = scenario.held_out.positions[0]
    sim = {'initial_position': '[' + ', '.join(repr(float(v)) for v in start) + ']',
           'rate_hz': 200.0}
    if scenario.orientation:
        sim['initial_orientation'] = ('[' + ', '.join(
            repr(float(v)) for v in scenario.held_out.orientations[0]) + ']')
    policy = {'dims': dims, 'rate_hz': POLICY_RATE_HZ}
    return [start_node('trainer_node', {'dims': dims, 'model_path': model_path}, out),
            start_node('policy_node', policy, out),
            start_node('sim_node', sim, out)]


def retrain_on(node, scenario: Scenario) -> bool:
    """Publish the training demonstrations, call ~/retrain and wait; return its success."""
    from cvf_ros.nodes.conversions import demonstration_to_path
    demo_pub = node.create_publisher(Path, 'demonstrations', 50)
    retrain = node.create_client(Trigger, 'cvf_trainer/retrain')
    deadline = time.monotonic() + 30.0
    while demo_pub.get_subscription_count() == 0 or not retrain.service_is_ready():
        if time.monotonic() > deadline:
            raise RuntimeError('the trainer did not come up within 30 s (see its log)')
        time.sleep(0.1)
    for demo in scenario.train:
        demo_pub.publish(demonstration_to_path(demo.positions, demo.times, scenario.dims,
                                               'world', orientations=demo.orientations))
    print(f'[demo] published {len(scenario.train)} demonstrations of {scenario.name} (metres)',
          flush=True)
    time.sleep(1.0)                  # let the trainer take them before retraining
    future = retrain.call_async(Trigger.Request())
    deadline = time.monotonic() + 120.0
    while not future.done():
        if time.monotonic() > deadline:
            raise RuntimeError('~/retrain did not answer within 120 s')
        time.sleep(0.05)
    answer = future.result()
    print(f'[demo] retrain: success={answer.success}: {answer.message}', flush=True)
    return answer.success


class Trace:
    """The poses the sim publishes: positions (3,) and orientations (4,), thread-safe."""

    def __init__(self, node):
        self._lock = threading.Lock()
        self._poses = []
        node.create_subscription(PoseStamped, 'pose', self._on_pose, qos_profile_sensor_data)

    def _on_pose(self, msg) -> None:
        p, o = msg.pose.position, msg.pose.orientation
        with self._lock:
            self._poses.append(((p.x, p.y, p.z), (o.x, o.y, o.z, o.w)))

    def arrays(self):
        """Return (positions (K, 3), orientations (K, 4)) received so far (K may be 0)."""
        with self._lock:
            poses = list(self._poses)
        return (np.array([p for p, _ in poses]).reshape(-1, 3),
                np.array([q for _, q in poses]).reshape(-1, 4))


def drive(procs: list, trace: Trace, scenario: Scenario, field, timeout: float) -> tuple:
    """
    Wait until the end effector is at the model's goal (or ``timeout``), printing the distance.

    :returns: ``(reached, distance m, angle rad (0 without orientation), seconds)``.
    """
    from cvf_ros.learning import rotations
    from cvf_ros.learning.pose_space import PoseSpace
    k = len(scenario.held_out.positions[0])
    goal = np.asarray(field.goal_[:k])
    goal_q = PoseSpace.from_annotations(field.annotations, field.n_dims_).goal_orientation
    t0 = last_print = time.monotonic()
    distance = angle = float('inf')
    while time.monotonic() - t0 < timeout:
        time.sleep(0.05)
        dead = [p.args[2] for p in procs if p.poll() is not None]
        if dead:
            raise RuntimeError(f'{dead} exited (see the logs)')
        positions, orientations = trace.arrays()
        if not len(positions):
            continue
        distance = float(np.linalg.norm(positions[-1, :k] - goal))
        angle = (float(rotations.angle_between(orientations[-1], goal_q))
                 if scenario.orientation else 0.0)
        if time.monotonic() - last_print > 0.5:
            print(f'[demo] t={time.monotonic() - t0:5.1f} s  distance to goal '
                  f'{distance * 1000:7.2f} mm' + (f', {math.degrees(angle):6.2f} deg'
                                                  if scenario.orientation else ''), flush=True)
            last_print = time.monotonic()
        if distance < REACH_TOLERANCE * 0.5 and angle < 0.5 * REACH_ANGLE:
            break
    reached = distance < REACH_TOLERANCE and angle < REACH_ANGLE
    return reached, distance, angle, time.monotonic() - t0


def report(field, scenario: Scenario, trace: Trace, result: tuple, args) -> None:
    """Print the in-process controller's result beside the DDS run's, and write the figure."""
    from cvf_ros.evaluation.plotting import plot_field
    reached, distance, angle, seconds = result
    turned = f', {math.degrees(angle):.2f} deg' if scenario.orientation else ''
    print(f'[demo] {"reached" if reached else "did NOT reach"} the goal: final distance '
          f'{distance * 1000:.2f} mm{turned} after {seconds:.1f} s', flush=True)
    offline = run_controller_offline(field, scenario, args.timeout)
    positions = offline[0] if scenario.orientation else offline
    k = positions.shape[1]
    print(f'[demo] the same controller in-process (exact poses, no DDS): final distance '
          f'{np.linalg.norm(positions[-1] - field.goal_[:k]) * 1000:.2f} mm after '
          f'{(len(positions) - 1) / POLICY_RATE_HZ:.1f} s', flush=True)
    path, orientations = trace.arrays()
    extra = (path, orientations) if scenario.orientation else path[:, :k]
    figure = os.path.join(args.out, 'closed_loop.png')
    plot_field(field, scenario.train + [scenario.held_out], figure,
               title=f'closed loop from held-out {scenario.held_out.name}: final distance '
               f'{distance * 1000:.2f} mm{turned}', extra_path=extra)
    print(f'[demo] wrote {figure}', flush=True)


def main(argv=None) -> int:
    """Run the demo; return 0 only if the end effector reached the goal."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--out', default='out', help='folder for the figure, model and logs')
    parser.add_argument('--start-demo', type=int, default=5, help='held-out LASA demo (4-6)')
    parser.add_argument('--pose', action='store_true', help='the 6-D pick-to-place instead')
    parser.add_argument('--timeout', type=float, default=60.0, help='s to reach the goal')
    args = parser.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.makedirs(args.out, exist_ok=True)
    scenario = pose_scenario() if args.pose else lasa_scenario(args.start_demo)
    model_path = os.path.join(os.path.abspath(args.out), 'closed_loop_model.npz')
    if os.path.exists(model_path):
        os.unlink(model_path)
    print(f'[demo] ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}; starting '
          f'trainer, policy and sim nodes (logs in {args.out}/)', flush=True)
    procs = start_nodes(scenario, model_path, args.out)
    rclpy.init()
    node = rclpy.create_node('cvf_closed_loop_demo')
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    trace = Trace(node)
    ok = False
    try:
        if retrain_on(node, scenario):
            from cvf_ros.learning.field import ContractingVectorField
            field = ContractingVectorField.load(model_path)
            result = drive(procs, trace, scenario, field, args.timeout)
            report(field, scenario, trace, result, args)
            ok = result[0]
    except RuntimeError as error:
        print(f'[demo] error: {error}', flush=True)
    finally:
        stop(executor, node, procs)
    return 0 if ok else 1


def stop(executor, node, procs: list) -> None:
    """Shut the demo's node down and stop the node processes (SIGINT, then kill)."""
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    for proc in procs:
        proc.send_signal(signal.SIGINT)
    for proc in procs:
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


if __name__ == '__main__':
    sys.exit(main())
