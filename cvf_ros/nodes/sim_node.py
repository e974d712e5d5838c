"""
cvf_sim: a kinematic end effector, to try the control loop without a robot.

It integrates ``cmd_vel`` (geometry_msgs/TwistStamped in ``frame_id``: linear m/s, angular
rad/s about the frame's axes) into a position and an orientation, and publishes them as ``pose``
(geometry_msgs/PoseStamped) at ``rate_hz``. The orientation turns on the unit quaternion
(``q <- exp(omega dt) q``, renormalised each step, so it never drifts off norm 1). A command
older than ``cmd_timeout`` counts as zero, like the watchdog of a real velocity controller.

Services: ``~/reset`` (std_srvs/Trigger) puts the end effector back at ``initial_position`` and
``initial_orientation``. Topic ``push`` (geometry_msgs/Vector3Stamped, m in ``frame_id``) moves
it by that displacement at once, as a shove would: a disturbance to recover from.
"""

import time

from cvf_ros.learning import rotations
from cvf_ros.nodes.conversions import twist_to_velocities, vector_to_displacement
from cvf_ros.nodes.params import declare_or_exit, Spec
from cvf_ros.nodes.runtime import guarded, run
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
import numpy as np
from rclpy.node import Node
from std_srvs.srv import Trigger


def _check_position(value, _pending):
    if not 1 <= len(value) <= 3:
        return f'initial_position needs 1 to 3 values [x, y, z], got {len(value)}'
    return None


def _check_orientation(value, _pending):
    reason = rotations.quaternion_rejection(value)
    return None if reason is None else f'initial_orientation [x, y, z, w]: {reason}'


PARAMETERS = (
    Spec('initial_position', [0.0, 0.0, 0.0],
         'Start position [x, y, z] in metres, in frame_id; a shorter list leaves the other axes '
         'at 0. Used at start-up and by ~/reset.', item_type=float, check=_check_position),
    Spec('initial_orientation', [0.0, 0.0, 0.0, 1.0],
         'Start orientation, unit quaternion [x, y, z, w] in frame_id. Used at start-up and by '
         '~/reset.', item_type=float, check=_check_orientation),
    Spec('rate_hz', 100.0, 'Integration and pose publishing rate, Hz.', positive=True,
         maximum=2000.0),
    Spec('frame_id', 'world', 'Frame of the published pose; commands in another (non-empty) '
         'frame are rejected.'),
    Spec('cmd_timeout', 0.5, 'A velocity command older than this (seconds) counts as zero; 0 '
         'keeps the last command forever.', minimum=0.0),
)

# After a stall (e.g. the process was descheduled) integrate at most this many periods at once
# so the end effector does not jump.
MAX_STEP_PERIODS = 5.0


class SimNode(Node):
    """Integrates cmd_vel into a position, published as pose at rate_hz."""

    def __init__(self):
        super().__init__('cvf_sim')
        self.params = declare_or_exit(self, PARAMETERS)
        self._position = self._initial_position()
        self._orientation = self._initial_orientation()
        self._velocity = np.zeros(3)
        self._angular = np.zeros(3)
        self._command_time = None    # monotonic seconds of the last accepted command
        self._last_step = time.monotonic()
        self._pose_pub = self.create_publisher(PoseStamped, 'pose', 10)
        self.create_subscription(TwistStamped, 'cmd_vel', guarded(self._on_command), 10)
        self.create_subscription(Vector3Stamped, 'push', guarded(self._on_push), 10)
        self.create_service(Trigger, '~/reset', guarded(self._on_reset))
        self._timer = self.create_timer(1.0 / self.params['rate_hz'], self._step)
        self.params.on_change(self._on_parameters)
        self.get_logger().info(f'simulating an end effector at {self._position.tolist()} m, '
                               f'{self.params["rate_hz"]:g} Hz, frame {self.params["frame_id"]!r}')

    def _initial_position(self) -> np.ndarray:
        position = np.zeros(3)
        values = self.params['initial_position']
        position[:len(values)] = values
        return position

    def _initial_orientation(self) -> np.ndarray:
        return rotations.check_quaternions(self.params['initial_orientation'])

    def _on_parameters(self, names) -> None:
        if 'rate_hz' in names:
            self._timer.cancel()
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(1.0 / self.params['rate_hz'], self._step)

    def _on_command(self, msg: TwistStamped) -> None:
        try:
            velocity, angular = twist_to_velocities(msg, self.params['frame_id'])
        except ValueError as error:
            self.get_logger().warn(f'ignoring cmd_vel: {error}', throttle_duration_sec=2.0)
            return
        self._velocity, self._angular = velocity, angular
        self._command_time = time.monotonic()

    def _on_push(self, msg: Vector3Stamped) -> None:
        try:
            displacement = vector_to_displacement(msg, self.params['frame_id'])
        except ValueError as error:
            self.get_logger().warn(f'ignoring push: {error}', throttle_duration_sec=2.0)
            return
        self._position = self._position + displacement
        self.get_logger().info(f'pushed by {displacement.tolist()} m')

    def _on_reset(self, _request, response):
        self._position = self._initial_position()
        self._orientation = self._initial_orientation()
        self._velocity = np.zeros(3)
        self._angular = np.zeros(3)
        self._command_time = None
        response.success = True
        response.message = f'end effector reset to {self._position.tolist()} m'
        return response

    def _step(self) -> None:
        now = time.monotonic()
        rate = self.params['rate_hz']
        dt = min(max(now - self._last_step, 0.0), MAX_STEP_PERIODS / rate)
        self._last_step = now
        timeout = self.params['cmd_timeout']
        if self._command_time is not None and (
                timeout <= 0.0 or now - self._command_time <= timeout):
            self._position = self._position + self._velocity * dt
            if self._angular.any():
                self._orientation = rotations.integrate(self._orientation, self._angular, dt)
        msg = PoseStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.params['frame_id']
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (
            float(v) for v in self._position)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in self._orientation)
        self._pose_pub.publish(msg)


def main(args=None) -> int:
    """Run the cvf_sim node until shut down."""
    return run(SimNode, args=args)


if __name__ == '__main__':
    raise SystemExit(main())
