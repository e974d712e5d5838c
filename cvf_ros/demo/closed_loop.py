"""
The closed-loop demo: LASA demonstrations -> trainer_node -> policy_node drives sim_node.

Starts the three nodes as separate processes (real DDS, localhost discovery), publishes LASA
Angle demonstrations 0-3 scaled to metres as ``nav_msgs/Path``, calls ``~/retrain``, and lets
the policy drive the simulated end effector from held-out demonstration 5's start (a start it
never saw) to the goal, printing the distance as it goes; then runs the policy's own controller
(``cvf_ros.control``) in-process from the same start on a kinematic point with exact poses,
so the DDS run can be compared with what the controller alone does. Writes
``out/closed_loop.png``
(demonstrations, field, the path the end effector took). Exit status 0 only if the end
effector ended within ``REACH_TOLERANCE`` of the goal.
"""

import argparse
import os
import signal
import subprocess
import sys
import threading
import time

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from std_srvs.srv import Trigger

MM = 1e-3                       # LASA is in millimetres; the robot in metres
REACH_TOLERANCE = 2e-3          # m
SHAPE = 'Angle'
POLICY_RATE_HZ = 500.0


def _stamp(seconds: float) -> Time:
    return Time(sec=int(seconds), nanosec=int(round((seconds % 1.0) * 1e9)))


def path_message(demo, frame_id: str = 'world') -> Path:
    """Return a demonstration (metres) as a Path whose pose stamps carry its timing."""
    msg = Path()
    msg.header.frame_id = frame_id
    for p, t in zip(demo.positions, demo.times):
        pose = PoseStamped()
        pose.header.frame_id = frame_id
        pose.header.stamp = _stamp(1000.0 + float(t))
        pose.pose.position.x, pose.pose.position.y = float(p[0]), float(p[1])
        pose.pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def start_node(module: str, params: dict, log_dir: str) -> subprocess.Popen:
    args = [sys.executable, '-m', f'cvf_ros.nodes.{module}', '--ros-args']
    for name, value in params.items():
        args += ['-p', f'{name}:={value}']
    log = open(os.path.join(log_dir, f'{module}.log'), 'w')
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)


def run_controller_offline(field, start: np.ndarray, timeout: float) -> np.ndarray:
    """
    Run the policy's controller, with the policy node's defaults, on a kinematic point.

    :param field: the model the policy node serves.
    :param start: (2,) start, m.
    :param timeout: s to run at most.
    :returns: (K, 2) positions, one per command period, until the demo's stopping distance.
    """
    from cvf_ros.control.admission import ModelSlot
    from cvf_ros.control.policy import Limits, PolicyController, simulate
    from cvf_ros.nodes.policy_node import PARAMETERS
    defaults = {spec.name: spec.default for spec in PARAMETERS}
    models = ModelSlot(['x', 'y'])
    models.install(field, 'the trained model')
    controller = PolicyController(models, Limits(
        rate_hz=POLICY_RATE_HZ, max_speed=defaults['max_linear_speed'],
        max_accel=defaults['max_linear_accel'], goal_tolerance=defaults['goal_tolerance']))
    return simulate(controller, start, timeout, stop_within=REACH_TOLERANCE * 0.5)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--out', default='out', help='folder for the figure, model and logs')
    parser.add_argument('--start-demo', type=int, default=5, help='held-out LASA demo (4-6)')
    parser.add_argument('--timeout', type=float, default=60.0, help='s to reach the goal')
    args = parser.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.makedirs(args.out, exist_ok=True)

    from cvf_ros.data.lasa import load_lasa
    from cvf_ros.learning.demonstrations import Demonstration
    demos = [Demonstration(d.positions * MM, d.times, d.velocities * MM, d.name)
             for d in load_lasa(SHAPE)]
    train, held_out = demos[:4], demos[args.start_demo]
    start = held_out.positions[0]
    model_path = os.path.join(os.path.abspath(args.out), 'closed_loop_model.npz')
    if os.path.exists(model_path):
        os.unlink(model_path)
    print(f'[demo] ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}; starting '
          f'trainer, policy and sim nodes (logs in {args.out}/)', flush=True)
    procs = [
        start_node('trainer_node', {'dims': "['x','y']", 'model_path': model_path}, args.out),
        start_node('policy_node', {'dims': "['x','y']", 'rate_hz': POLICY_RATE_HZ}, args.out),
        start_node('sim_node', {'initial_position': f'[{float(start[0])!r}, '
                                                    f'{float(start[1])!r}, 0.0]',
                                'rate_hz': 200.0}, args.out),
    ]
    rclpy.init()
    node = rclpy.create_node('cvf_closed_loop_demo')
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    trace, lock = [], threading.Lock()

    def on_pose(msg):
        with lock:
            trace.append((msg.pose.position.x, msg.pose.position.y))

    node.create_subscription(PoseStamped, 'pose', on_pose, qos_profile_sensor_data)
    demo_pub = node.create_publisher(Path, 'demonstrations', 50)
    retrain = node.create_client(Trigger, 'cvf_trainer/retrain')
    ok = False
    try:
        deadline = time.monotonic() + 30.0
        while (demo_pub.get_subscription_count() == 0 or not retrain.service_is_ready()):
            if time.monotonic() > deadline:
                raise RuntimeError('the trainer did not come up within 30 s (see its log)')
            time.sleep(0.1)
        for demo in train:
            demo_pub.publish(path_message(demo))
        print(f'[demo] published {len(train)} LASA {SHAPE} demonstrations (metres)', flush=True)
        time.sleep(1.0)                  # let the trainer take them before retraining
        future = retrain.call_async(Trigger.Request())
        deadline = time.monotonic() + 120.0
        while not future.done():
            if time.monotonic() > deadline:
                raise RuntimeError('~/retrain did not answer within 120 s')
            time.sleep(0.05)
        answer = future.result()
        print(f'[demo] retrain: success={answer.success}: {answer.message}', flush=True)
        if not answer.success:
            return 1
        goal = np.zeros(2)
        t0 = time.monotonic()
        last_print = 0.0
        distance = float('inf')
        while time.monotonic() - t0 < args.timeout:
            time.sleep(0.05)
            dead = [p.args[2] for p in procs if p.poll() is not None]
            if dead:
                raise RuntimeError(f'{dead} exited (see the logs in {args.out}/)')
            with lock:
                current = np.array(trace[-1]) if trace else start
            distance = float(np.linalg.norm(current - goal))
            if time.monotonic() - last_print > 0.5:
                print(f'[demo] t={time.monotonic() - t0:5.1f} s  distance to goal '
                      f'{distance * 1000:7.2f} mm', flush=True)
                last_print = time.monotonic()
            if distance < REACH_TOLERANCE * 0.5:
                break
        ok = distance < REACH_TOLERANCE
        print(f'[demo] {"reached" if ok else "did NOT reach"} the goal: final distance '
              f'{distance * 1000:.2f} mm after {time.monotonic() - t0:.1f} s', flush=True)
        from cvf_ros.evaluation.plotting import plot_field
        from cvf_ros.learning.field import ContractingVectorField
        field = ContractingVectorField.load(model_path)
        offline = run_controller_offline(field, start, args.timeout)
        print(f'[demo] the same controller in-process (exact poses, no DDS): final distance '
              f'{np.linalg.norm(offline[-1] - goal) * 1000:.2f} mm after '
              f'{(len(offline) - 1) / POLICY_RATE_HZ:.1f} s', flush=True)
        with lock:
            path = np.array(trace) if trace else start[None]
        figure = os.path.join(args.out, 'closed_loop.png')
        plot_field(field, demos, figure, title=f'closed loop from held-out {held_out.name}: '
                   f'final distance {distance * 1000:.2f} mm', extra_path=path)
        print(f'[demo] wrote {figure}', flush=True)
    except RuntimeError as error:
        print(f'[demo] error: {error}', flush=True)
        ok = False
    finally:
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
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
