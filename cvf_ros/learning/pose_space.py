"""
The state a field is learned on when it commands a pose: position axes and orientation.

``dims`` names the state's axes: position axes out of ``('x', 'y', 'z')`` and, optionally, the
three orientation axes ``('rx', 'ry', 'rz')`` last. The orientation part of the state is the
rotation vector of the pose's orientation relative to the goal orientation, in the world frame,

    r = log(q * q_goal^-1)   (rad, angle in [0, pi], hemisphere w >= 0, so q and -q agree)

times a fixed ``orientation_scale`` (length unit per rad), so that the motion in orientation
weighs in the fit :data:`ORIENTATION_WEIGHT` times as much as the motion in position (RMS;
less for turns smaller than :data:`FULL_TURN`, see :meth:`PoseSpace.from_demonstrations`).
The goal orientation is the mean of the demonstrations' final orientations, so ``r = 0`` is the
goal and the field's equilibrium is exactly there; a field contracting in these coordinates is
contracting in ``(p, r)`` with the constant metric ``diag(1, scale^2)``.

The field's velocity on the orientation axes is ``scale * dr/dt``; a command is the world-frame
angular velocity ``omega = J_l(r) dr/dt`` (rad/s, :func:`~cvf_ros.learning.rotations.
left_jacobian`). ``r`` is continuous except at angle pi from the goal: demonstrations must stay
within :data:`MAX_DEMONSTRATED_ANGLE` of it, and a pose turned more than pi from the goal is
driven back the shorter way.

Without orientation axes the space is the identity on positions: what a position-only model
always meant, and what model files made before orientation existed keep meaning.
"""

from dataclasses import dataclass, replace
import math
from typing import Optional, Sequence, Tuple

from cvf_ros.learning import rotations
from cvf_ros.learning.demonstrations import Demonstration, validate_demonstrations
import numpy as np

POSITION_AXES = ('x', 'y', 'z')
ORIENTATION_AXES = ('rx', 'ry', 'rz')
# The orientation scale is ORIENTATION_WEIGHT x the RMS distance to the goal over the RMS angle
# to it, for turns of at least FULL_TURN (rad, RMS). The weight trades position accuracy against
# orientation accuracy; the survey over seeds that chose it is in docs/orientation.md. A smaller
# turn weighs less, (angle / FULL_TURN)^2 of the motion in position: a tool held pointing down
# has a turn of its sensor's noise alone, which would be blown up to the motion's size.
ORIENTATION_WEIGHT = 1.0
FULL_TURN = 0.5
# And the scale is at least MIN_ORIENTATION_SCALE (m/rad: a turn counts as the motion of a point
# 10 cm from the tool's centre): a wrist turning on the spot (a valve, a screw) must not have its
# turn shrunk to the size of the positions' noise, nor a turn held still have the field's
# errors on it multiplied into the angular command (which is the state's velocity / scale).
MIN_ORIENTATION_SCALE = 0.1
# The rotation vector jumps at pi from the goal; demonstrations stay clear of that.
MAX_DEMONSTRATED_ANGLE = 0.9 * math.pi


def dim_names(dims) -> tuple:
    """Return ``dims`` (a sequence, or a comma-separated string) as a tuple of names."""
    if isinstance(dims, str):
        dims = [d.strip() for d in dims.split(',') if d.strip()]
    return tuple(str(d) for d in dims)


def split_dims(dims) -> Tuple[Tuple[int, ...], bool]:
    """
    Validate axis names; return the position axes' indices into (x, y, z) and the orientation.

    :param dims: non-empty sequence of distinct names (or a comma-separated string) out of
        ``x, y, z`` and, all three and after them, ``rx, ry, rz``.
    :returns: e.g. ``['x', 'z'] -> ((0, 2), False)``, ``['x', 'y', 'z', 'rx', 'ry', 'rz'] ->
        ((0, 1, 2), True)``.
    :raises ValueError: the reason the names are not valid.
    """
    dims = list(dim_names(dims))
    if not dims:
        raise ValueError('dims is empty: name at least one axis out of x, y, z')
    bad = [d for d in dims if d not in POSITION_AXES + ORIENTATION_AXES]
    if bad:
        raise ValueError(f'dims {dims}: unknown axis {bad[0]!r}, expected names out of x, y, z '
                         '(position) and rx, ry, rz (orientation)')
    if len(set(dims)) != len(dims):
        raise ValueError(f'dims {dims}: an axis is named twice')
    position = [d for d in dims if d in POSITION_AXES]
    orientation = [d for d in dims if d in ORIENTATION_AXES]
    if orientation and orientation != list(ORIENTATION_AXES):
        raise ValueError(f'dims {dims}: orientation is all of rx, ry, rz (one rotation vector) '
                         'or none of them')
    if orientation and dims[-3:] != list(ORIENTATION_AXES):
        raise ValueError(f'dims {dims}: rx, ry, rz come after the position axes')
    if not position:
        raise ValueError(f'dims {dims}: name at least one position axis out of x, y, z')
    return tuple(POSITION_AXES.index(d) for d in position), bool(orientation)


@dataclass(frozen=True)
class PoseSpace:
    """
    The map between poses and field states; see the module docstring.

    :param dims: the state's axis names; empty: the identity on states of any size, no axes
        named (a model fitted through the Python API).
    :param goal_orientation: (4,) unit quaternion ``[x, y, z, w]`` at ``r = 0`` (None without
        orientation axes).
    :param orientation_scale: length unit per rad of the state's orientation axes.
    """

    dims: tuple
    goal_orientation: Optional[np.ndarray] = None
    orientation_scale: float = 1.0

    def __post_init__(self):
        # No dims: the identity on states of any size (a model of the Python API, no axes).
        index, orientation = split_dims(self.dims) if len(self.dims) else ((), False)
        object.__setattr__(self, 'dims', tuple(self.dims))
        object.__setattr__(self, 'position_index', index)
        object.__setattr__(self, 'has_orientation', orientation)
        if orientation:
            if self.goal_orientation is None:
                raise ValueError('an orientation space needs a goal orientation')
            object.__setattr__(self, 'goal_orientation', rotations.check_quaternions(
                np.asarray(self.goal_orientation, dtype=float).reshape(4), 'goal orientation'))
            scale = float(self.orientation_scale)
            if not (math.isfinite(scale) and scale > 0.0):
                raise ValueError(f'orientation_scale must be > 0, got {scale}')
            object.__setattr__(self, 'orientation_scale', scale)
            object.__setattr__(self, '_goal_inverse', rotations.conjugate(self.goal_orientation))

    @property
    def n_dims(self) -> int:
        """Return the number of state components."""
        return len(self.dims)

    @property
    def n_position(self) -> int:
        """Return the number of position components (the first ones of a state)."""
        return len(self.position_index)

    @classmethod
    def from_demonstrations(cls, dims, demos: Sequence[Demonstration]) -> 'PoseSpace':
        """
        Fit the space to validated demonstrations on ``dims``' position axes.

        With orientation axes every demonstration must carry ``orientations`` (T, 4); the goal
        orientation is the mean of their final orientations and the scale the RMS distance to
        the goal over the RMS angle to it (for turns of :data:`FULL_TURN` or more, less for
        smaller ones, at least :data:`MIN_ORIENTATION_SCALE`).

        :raises ValueError: a demonstration without orientations, or one that turns more than
            :data:`MAX_DEMONSTRATED_ANGLE` from the goal orientation.
        """
        dims = dim_names(dims)
        if not split_dims(dims)[1]:
            return cls(dims)
        missing = [d.name or str(i) for i, d in enumerate(demos) if d.orientations is None]
        if missing:
            raise ValueError(f'dims {list(dims)} name orientation, but demonstration '
                             f'{missing[0]} carries no orientations')
        goal_q = rotations.mean_orientation(np.array([d.orientations[-1] for d in demos]))
        goal_p = np.mean([d.positions[-1] for d in demos], axis=0)
        inverse = rotations.conjugate(goal_q)
        distances, angles = [], []
        for i, demo in enumerate(demos):
            r = rotations.log(rotations.multiply(demo.orientations, inverse))
            angle = np.linalg.norm(r, axis=1)
            if angle.max() > MAX_DEMONSTRATED_ANGLE:
                k = int(np.argmax(angle))
                raise ValueError(
                    f'demonstration {demo.name or i}, sample {k}: turned '
                    f'{math.degrees(angle[k]):.1f} deg from the goal orientation, more than '
                    f'{math.degrees(MAX_DEMONSTRATED_ANGLE):.0f} (the rotation vector is '
                    'discontinuous at 180 deg)')
            angles.append(angle)
            distances.append(np.linalg.norm(demo.positions - goal_p, axis=1))
        rms_distance = float(np.sqrt(np.mean(np.concatenate(distances) ** 2)))
        rms_angle = float(np.sqrt(np.mean(np.concatenate(angles) ** 2)))
        if rms_angle >= FULL_TURN:
            scale = ORIENTATION_WEIGHT * rms_distance / rms_angle
        else:
            scale = ORIENTATION_WEIGHT * rms_distance * rms_angle / FULL_TURN ** 2
        scale = max(scale, MIN_ORIENTATION_SCALE)
        return cls(dims, goal_q, scale)

    def with_goal_orientation(self, q) -> 'PoseSpace':
        """Return this space with ``r = 0`` at orientation ``q`` (4,): the goal turned to it."""
        if not self.has_orientation:
            return self
        return replace(self, goal_orientation=np.asarray(q, dtype=float))

    def states(self, positions, orientations=None) -> np.ndarray:
        """
        Return the state of each pose as a field state, (T, n).

        :param positions: (T, k) positions on the position axes (or (k,)).
        :param orientations: (T, 4) unit quaternions (or (4,)); needed with orientation axes.
        """
        positions = np.asarray(positions, dtype=float)
        if not self.has_orientation:
            return positions
        if orientations is None:
            raise ValueError(f'dims {list(self.dims)} need the orientation of each pose')
        r = rotations.log(rotations.multiply(orientations, self._goal_inverse))
        return np.concatenate([positions, self.orientation_scale * r], axis=-1)

    def state(self, position: np.ndarray, q) -> np.ndarray:
        """
        Return :meth:`states` of one pose, (k,) position and (4,) quaternion, as (n,).

        Plain floats and ``math`` for the control loop's tick: numpy's per-call overhead on
        4-vectors is most of the cost otherwise.
        """
        gx, gy, gz, gw = self._goal_inverse
        x, y, z, w = (float(v) for v in q)
        rx = w * gx + x * gw + y * gz - z * gy      # q * q_goal^-1, as rotations.multiply
        ry = w * gy - x * gz + y * gw + z * gx
        rz = w * gz + x * gy - y * gx + z * gw
        rw = w * gw - x * gx - y * gy - z * gz
        if rw < 0.0:
            rx, ry, rz, rw = -rx, -ry, -rz, -rw
        norm = math.sqrt(rx * rx + ry * ry + rz * rz)
        factor = (2.0 * math.atan2(norm, rw) / norm if norm > rotations.SMALL_ANGLE
                  else 2.0 / rw)
        factor *= self.orientation_scale
        out = np.empty(self.n_dims)
        out[:self.n_position] = position
        out[self.n_position:] = (rx * factor, ry * factor, rz * factor)
        return out

    def rotation_vectors(self, states) -> np.ndarray:
        """Return the rotation vectors (..., 3), rad, of states (..., n) from the goal."""
        return np.asarray(states, dtype=float)[..., self.n_position:] / self.orientation_scale

    def orientations(self, states) -> np.ndarray:
        """Return the orientation quaternion of each field state (..., n), as (..., 4)."""
        return rotations.multiply(rotations.exp(self.rotation_vectors(states)),
                                  self.goal_orientation)

    def command(self, state, velocity) -> np.ndarray:
        """
        Return what to command at ``state`` (n,) for the field velocity there, (n,).

        Its position part is the field's (length unit/s); its orientation part is the world-
        frame angular velocity, rad/s.
        """
        velocity = np.asarray(velocity, dtype=float)
        if not self.has_orientation:
            return velocity
        # Plain floats for the tick, as rotations.left_jacobian(r) @ dr/dt.
        k, scale = self.n_position, self.orientation_scale
        x, y, z = (float(v) / scale for v in state[k:])
        u, v, w = (float(c) / scale for c in velocity[k:])
        angle = math.sqrt(x * x + y * y + z * z)
        if angle < 1e-4:
            a, b = 0.5 - angle * angle / 24.0, 1.0 / 6.0 - angle * angle / 120.0
        else:
            a = (1.0 - math.cos(angle)) / angle ** 2
            b = (angle - math.sin(angle)) / angle ** 3
        cx, cy, cz = y * w - z * v, z * u - x * w, x * v - y * u     # r x rate
        dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx  # r x (r x rate)
        out = np.empty(velocity.shape[0])
        out[:k] = velocity[:k]
        out[k:] = (u + a * cx + b * dx, v + a * cy + b * dy, w + a * cz + b * dz)
        return out

    def angular_velocities(self, states, velocities) -> np.ndarray:
        """Return world-frame angular velocities (T, 3), rad/s, of state velocities (T, n)."""
        r = self.rotation_vectors(states)
        rate = np.asarray(velocities, dtype=float)[..., self.n_position:] / self.orientation_scale
        return np.einsum('...ij,...j->...i', rotations.left_jacobian(r), rate)

    def goal_state(self, position_goal) -> np.ndarray:
        """Return the state (n,) of the goal: ``position_goal`` (k,) and, if any, ``r = 0``."""
        position_goal = np.asarray(position_goal, dtype=float).reshape(-1)
        if not self.has_orientation:
            return position_goal
        return np.concatenate([position_goal, np.zeros(3)])

    def encode(self, demos: Sequence[Demonstration]) -> list:
        """Return the demonstrations as validated state demonstrations (T, n), names kept."""
        return validate_demonstrations([
            Demonstration(self.states(d.positions, d.orientations), d.times, name=d.name)
            for d in demos])

    def annotations(self) -> dict:
        """Return the model-file annotations that rebuild this space."""
        out = {'dims': list(self.dims)}
        if self.has_orientation:
            out['orientation_goal'] = [float(v) for v in self.goal_orientation]
            out['orientation_scale'] = self.orientation_scale
        return out

    @classmethod
    def from_annotations(cls, annotations, n_dims: int) -> 'PoseSpace':
        """
        Rebuild the space of a model (``annotations``, ``n_dims`` state components).

        A model without ``dims`` (made by the Python API) gets the identity space (``dims``
        empty), as before orientation existed.

        :raises ValueError: dims that do not match ``n_dims``, or orientation without its goal.
        """
        annotations = annotations or {}
        dims = annotations.get('dims')
        if dims is None:
            return cls(())   # the identity, whatever the number of axes
        dims = tuple(str(d) for d in dims)
        if len(dims) != n_dims:
            raise ValueError(f'the model names dims {list(dims)} but has {n_dims} dimensions')
        if not split_dims(dims)[1]:
            return cls(dims)
        try:
            goal = np.asarray(annotations['orientation_goal'], dtype=float)
            scale = float(annotations['orientation_scale'])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f'the model names orientation dims but its orientation goal or '
                             f'scale is missing or bad ({error})') from None
        return cls(dims, goal, scale)


def learned_states(dims, demos: Sequence[Demonstration]) -> Optional[list]:
    """
    Return the demonstrations as the states a field on ``dims`` learns, None without orientation.

    :raises ValueError: as :meth:`PoseSpace.from_demonstrations`.
    """
    if not split_dims(dims)[1]:
        return None
    return PoseSpace.from_demonstrations(dims, demos).encode(demos)


def fit_pose_field(field, demos, dims, goal=None):
    """
    Fit ``field`` (an unfitted ContractingVectorField) on demonstrations of a pose.

    :param demos: validated Demonstrations on ``dims``' position axes, with ``orientations``
        when ``dims`` name orientation.
    :param dims: the state's axis names.
    :param goal: (k,) position goal, or None for the mean final position.
    :returns: ``(field, space, state_demos)``: the fitted field, with the space's annotations,
        its :class:`PoseSpace`, and the demonstrations as states.
    """
    space = PoseSpace.from_demonstrations(dims, demos)
    states = space.encode(demos) if space.has_orientation else list(demos)
    if goal is None and space.has_orientation:
        goal = np.mean([d.positions[-1] for d in demos], axis=0)
    field.fit(states, goal=None if goal is None else space.goal_state(goal))
    field.annotations.update(space.annotations())
    return field, space, states
