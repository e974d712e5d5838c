"""
Figures of a field: streamlines, demonstrations, grid rollouts, contraction and potential.

A field with orientation axes (:func:`plot_pose_field`) is drawn as its rollouts in 3-D with
the tool's frame along them, and the angle to the goal orientation over time. A 3-D field
(:func:`plot_field_3d`) is drawn as a 3-D view of the demonstrations and of
rollouts from the corners and the middle of their bounding box, and as its three plane
projections (x-y, x-z, y-z), each with the in-plane streamlines of the field on the plane
through the goal.

Panels (the paper's Figures 2-4): the field's streamlines with the demonstrations and rollouts
from grid starts; contours of the largest eigenvalue of the symmetric Jacobian (negative =
contracting, the contraction tube) and the certified region (balls from which the learned
field provably converges, ``cvf_ros.learning.convergence``); for a curl-free field, contours of
its potential V.
"""

import textwrap

import numpy as np


def plot_field(field, demos, path: str, title: str = '', grid_size: int = 4,
               resolution: int = 60, extra_path=None) -> str:
    """
    Write a PNG of ``field`` with ``demos``; returns ``path``.

    Parameters
    ----------
    field
        a fitted 2-D ContractingVectorField.
    demos
        list of Demonstration (positions in the field's units).
    path
        output PNG path.
    title
        figure title.
    grid_size
        grid starts per axis for the rollouts.
    resolution
        grid points per axis for streamlines and contours.
    extra_path
        optional (K, 2) path to draw on top (e.g. the end effector's); for a pose field
        ``(positions (K, 3), orientations (K, 4))``.

    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from cvf_ros.learning.pose_space import PoseSpace

    if PoseSpace.from_annotations(field.annotations, field.n_dims_).has_orientation:
        return plot_pose_field(field, demos, path, title=title, extra_path=extra_path)
    if field.n_dims_ == 3:
        return plot_field_3d(field, demos, path, title=title, resolution=resolution // 2)
    if field.n_dims_ != 2:
        raise ValueError(f'plotting needs a 2-D or 3-D field, this one has {field.n_dims_} '
                         'dimensions')
    points = np.vstack([d.positions for d in demos] + [field.goal_[None]])
    lo, hi = points.min(axis=0), points.max(axis=0)
    margin = 0.2 * (hi - lo)
    lo, hi = lo - margin, hi + margin
    xs, ys = np.linspace(lo[0], hi[0], resolution), np.linspace(lo[1], hi[1], resolution)
    X, Y = np.meshgrid(xs, ys)
    states = np.column_stack([X.ravel(), Y.ravel()])
    V = field(states)
    # The contracting part is the path field g (f = s g; the speed ratio s may accelerate it).
    J = field.path_jacobian(states)
    max_eig = np.linalg.eigvalsh(0.5 * (J + J.transpose(0, 2, 1)))[:, -1].reshape(X.shape)
    curl_free = getattr(field, 'kernel_', '') == 'curl_free'
    n_panels = 3 if curl_free else 2
    fig, axes = plt.subplots(1, n_panels, figsize=(6 * n_panels, 5.2))

    _draw_rollouts(axes[0], field, demos, (xs, ys, X, V), points, (lo, hi), grid_size,
                   extra_path)

    _draw_contraction(fig, axes[1], field, demos, X, Y, max_eig)
    if curl_free:
        _draw_potential(fig, axes[2], field, states, xs, ys, X, Y, V)
    for ax in axes:
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect('equal')
    return _save(fig, path, title, width=160, dpi=110)


def _draw_contraction(fig, ax, field, demos, X, Y, max_eig) -> None:
    """Draw the largest eigenvalue of Sym J over the grid, its zero line and the region."""
    bound = max(abs(max_eig.min()), abs(max_eig.max()))
    contour = ax.contourf(X, Y, max_eig, levels=21, cmap='RdBu_r', vmin=-bound, vmax=bound)
    ax.contour(X, Y, max_eig, levels=[0.0], colors='k', linewidths=1.2)
    fig.colorbar(contour, ax=ax, label='largest eigenvalue of sym. Jacobian (1/s)')
    for d in demos:
        ax.plot(d.positions[:, 0], d.positions[:, 1], 'k-', lw=0.6)
    _draw_region(ax, field)
    ax.set_title('contraction (blue: contracting; green: certified)')


def _draw_potential(fig, ax, field, states, xs, ys, X, Y, V) -> None:
    """Draw a curl-free field's potential V over the grid, with the field's streamlines."""
    P = field.potential(states).reshape(X.shape)
    contour = ax.contourf(X, Y, P, levels=30, cmap='viridis')
    fig.colorbar(contour, ax=ax, label='potential V')
    ax.streamplot(xs, ys, V[:, 0].reshape(X.shape), V[:, 1].reshape(X.shape),
                  color='w', density=0.8, linewidth=0.5, arrowsize=0.6)
    ax.set_title('potential V (f = -grad V)')


def _draw_rollouts(ax, field, demos, grid, points, box, grid_size, extra_path) -> None:
    """Streamlines of ``field``, the demonstrations, rollouts from a grid, the extra path."""
    from cvf_ros.evaluation.rollout import rollout
    xs, ys, X, V = grid
    lo, hi = box
    duration = float(np.mean([d.duration for d in demos]))
    speed = np.linalg.norm(V, axis=1).reshape(X.shape)
    ax.streamplot(xs, ys, V[:, 0].reshape(X.shape), V[:, 1].reshape(X.shape), color=speed,
                  cmap='Blues', density=1.3, linewidth=0.8, arrowsize=0.8)
    for i, d in enumerate(demos):
        ax.plot(d.positions[:, 0], d.positions[:, 1], 'k.', ms=1.5,
                label='demonstrations' if i == 0 else None)
    g0 = np.linspace(points.min(axis=0)[0], points.max(axis=0)[0], grid_size)
    g1 = np.linspace(points.min(axis=0)[1], points.max(axis=0)[1], grid_size)
    for k, start in enumerate(np.array(np.meshgrid(g0, g1)).reshape(2, -1).T):
        r = rollout(field, start, 30 * duration, goal=field.goal_,
                    goal_radius=1e-3 * float(np.linalg.norm(hi - lo)))
        ax.plot(r.positions[:, 0], r.positions[:, 1], '-', color='tab:green', lw=1.2,
                label='rollouts from grid starts' if k == 0 else None)
        ax.plot(*start, 's', color='tab:green', ms=4)
    if extra_path is not None:
        extra_path = np.asarray(extra_path)
        ax.plot(extra_path[:, 0], extra_path[:, 1], '-', color='tab:orange', lw=2.5,
                label='end effector')
    ax.plot(*field.goal_, '*', color='tab:red', ms=14, label='goal')
    ax.set_title('field, demonstrations and rollouts')
    ax.legend(loc='best', fontsize=8)


def _draw_region(ax, field) -> None:
    """Draw the certified region's balls (user units) in green."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    region = getattr(field, 'region_', None)
    if region is None or not len(region):
        return
    centres = region.centres * field.length_scale_ + field.goal_
    radii = region.radii * field.length_scale_
    patches = [Circle(c, r) for c, r in zip(centres, radii)]
    ax.add_collection(PatchCollection(patches, facecolor='tab:green', edgecolor='tab:green',
                                      alpha=0.5, linewidth=0.3))


PLANES = ((0, 1), (0, 2), (1, 2))


def plot_field_3d(field, demos, path: str, title: str = '', resolution: int = 30,
                  axis_names=None) -> str:
    """
    Write a PNG of a 3-D ``field`` with ``demos``: a 3-D view and three projections.

    Parameters
    ----------
    field
        a fitted 3-D ContractingVectorField.
    demos
        list of Demonstration, positions (T, 3) in the field's units.
    path
        output PNG path; returned.
    title
        figure title.
    resolution
        grid points per axis of each plane's streamlines.
    axis_names
        names of the three axes (default: the model's dims, else x, y, z).

    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from cvf_ros.evaluation.rollout import rollout

    if field.n_dims_ != 3:
        raise ValueError(f'plot_field_3d needs a 3-D field, this one has {field.n_dims_}')
    names = list(axis_names or field.annotations.get('dims') or ['x', 'y', 'z'])
    goal = np.asarray(field.goal_, dtype=float)
    points = np.vstack([d.positions for d in demos] + [goal[None]])
    lo, hi = points.min(axis=0), points.max(axis=0)
    margin = 0.2 * np.maximum(hi - lo, 1e-9)
    lo, hi = lo - margin, hi + margin
    duration = float(np.mean([d.duration for d in demos]))
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float)
    inner_lo, inner_hi = points.min(axis=0), points.max(axis=0)
    starts = np.vstack([inner_lo + corners * (inner_hi - inner_lo),
                        0.5 * (inner_lo + inner_hi)])
    radius = 1e-3 * float(np.linalg.norm(hi - lo))
    rollouts = [rollout(field, start, 30 * duration, goal=goal, goal_radius=radius).positions
                for start in starts]

    fig = plt.figure(figsize=(22, 5.4))
    _draw_3d_view(fig.add_subplot(1, 4, 1, projection='3d'), demos, rollouts, starts, goal,
                  names)
    for panel, plane in enumerate(PLANES, start=2):
        _draw_plane(fig.add_subplot(1, 4, panel), field, demos, rollouts, goal, plane,
                    (lo, hi), resolution, names)
    return _save(fig, path, title, width=200)


def _draw_3d_view(ax, demos, rollouts, starts, goal, names) -> None:
    """Draw the demonstrations and the rollouts from the box's corners in 3-D."""
    for i, d in enumerate(demos):
        ax.plot(*d.positions.T, 'k-', lw=0.8, label='demonstrations' if i == 0 else None)
    for k, r in enumerate(rollouts):
        ax.plot(*r.T, '-', color='tab:green', lw=1.0,
                label='rollouts from box corners' if k == 0 else None)
    ax.scatter(*starts.T, color='tab:green', s=8)
    ax.scatter(*goal, color='tab:red', marker='*', s=120, label='goal')
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_zlabel(names[2])
    ax.set_title('3-D view')
    ax.legend(loc='upper left', fontsize=7)


def _draw_plane(ax, field, demos, rollouts, goal, plane, box, resolution, names) -> None:
    """Draw the field's streamlines on the plane (i, j) through the goal, paths projected."""
    (i, j), (lo, hi) = plane, box
    us = np.linspace(lo[i], hi[i], resolution)
    vs = np.linspace(lo[j], hi[j], resolution)
    U, V = np.meshgrid(us, vs)
    states = np.tile(goal, (U.size, 1))
    states[:, i], states[:, j] = U.ravel(), V.ravel()
    F = field(states)
    speed = np.linalg.norm(F, axis=1).reshape(U.shape)
    ax.streamplot(us, vs, F[:, i].reshape(U.shape), F[:, j].reshape(U.shape), color=speed,
                  cmap='Blues', density=1.0, linewidth=0.7, arrowsize=0.7)
    for d in demos:
        ax.plot(d.positions[:, i], d.positions[:, j], 'k.', ms=1.2)
    for r in rollouts:
        ax.plot(r[:, i], r[:, j], '-', color='tab:green', lw=1.0)
    ax.plot(goal[i], goal[j], '*', color='tab:red', ms=12)
    ax.set_xlim(lo[i], hi[i])
    ax.set_ylim(lo[j], hi[j])
    ax.set_aspect('equal')
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    other = names[3 - i - j]
    ax.set_title(f'{names[i]}-{names[j]}: field on {other} = {goal[3 - i - j]:.3g} '
                 '(the goal), paths projected', fontsize=9)


def _frames(q: np.ndarray) -> np.ndarray:
    """Return the rotation matrices (..., 3, 3) of ``[x, y, z, w]`` unit quaternions (..., 4)."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def plot_pose_field(field, demos, path: str, title: str = '', n_frames: int = 8,
                    extra_path=None) -> str:
    """
    Write a PNG of a pose ``field`` (position and orientation axes) with ``demos``.

    Left: the demonstrations and the field's rollout from each demonstration's start pose in
    3-D, with the tool's frame (x red, y green, z blue) at ``n_frames`` points along each
    rollout and at the goal. Right: the angle (deg) to the goal orientation over time, of the
    rollouts and of the demonstrations.

    Parameters
    ----------
    field
        a fitted ContractingVectorField whose annotations name orientation dims.
    demos
        list of Demonstration with positions (T, k) on the model's position axes and
        orientations (T, 4); without orientations the rollouts start at the goal orientation.
    path
        output PNG path; returned.
    title
        figure title.
    n_frames
        frames drawn along each rollout, evenly spaced in time.
    extra_path
        optional ``(positions (K, 3), orientations (K, 4))`` drawn on top with its frames
        (e.g. the end effector's, sampled at a fixed rate).

    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from cvf_ros.evaluation.rollout import rollout
    from cvf_ros.learning.pose_space import PoseSpace

    space = PoseSpace.from_annotations(field.annotations, field.n_dims_)
    if not space.has_orientation or space.n_position != 3:
        raise ValueError('plot_pose_field needs a field on x, y, z and orientation, this one '
                         f'has dims {list(space.dims)}')
    goal = np.asarray(field.goal_, dtype=float)
    duration = float(np.mean([d.duration for d in demos]))
    points = np.vstack([d.positions for d in demos] + [goal[None, :3]])
    size = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    starts = [space.states(d.positions[0], space.goal_orientation if d.orientations is None
                           else d.orientations[0]) for d in demos]
    rollouts = [rollout(field, start, 10 * duration, t_eval=np.linspace(0, 10 * duration, 500))
                for start in starts]

    fig = plt.figure(figsize=(14, 6))
    _draw_pose_rollouts(fig.add_subplot(1, 2, 1, projection='3d'), space, demos, rollouts,
                        goal, 0.06 * size, duration, n_frames, extra_path)
    _draw_angles(fig.add_subplot(1, 2, 2), space, demos, rollouts, duration)
    return _save(fig, path, title, width=160)


def _draw_frame(ax, origin, frame, length: float, lw: float) -> None:
    """Draw the tool frame (3, 3) at ``origin``: x red, y green, z blue, ``length`` long."""
    for axis, colour in enumerate(('tab:red', 'tab:green', 'tab:blue')):
        ax.quiver(*origin[:3], *(length * frame[:, axis]), color=colour, lw=lw)


def _draw_pose_rollouts(ax, space, demos, rollouts, goal, length, duration, n_frames,
                        extra_path) -> None:
    """Draw the demonstrations and rollouts in 3-D, tool frames along them and at the goal."""
    for i, d in enumerate(demos):
        ax.plot(*d.positions.T, 'k-', lw=0.8, label='demonstrations' if i == 0 else None)
    for k, r in enumerate(rollouts):
        ax.plot(*r.positions[:, :3].T, '-', color='tab:orange', lw=1.0,
                label='rollouts from their starts' if k == 0 else None)
        # The motion is early in the horizon: frames over the first 1.5 demonstrated durations.
        when = np.linspace(0.0, 1.5 * duration, n_frames)
        index = np.searchsorted(r.times, when).clip(0, len(r.times) - 1)
        for state in r.positions[index]:
            _draw_frame(ax, state, _frames(space.orientations(state)), length, 1.0)
    if extra_path is not None:
        positions, orientations = (np.asarray(a, dtype=float) for a in extra_path)
        ax.plot(*positions.T, '-', color='tab:purple', lw=2.0, label='end effector')
        for i in np.linspace(0, len(positions) - 1, n_frames).astype(int):
            _draw_frame(ax, positions[i], _frames(orientations[i]), length, 2.0)
    _draw_frame(ax, goal, _frames(space.goal_orientation), 1.5 * length, 2.0)
    ax.scatter(*goal[:3], color='tab:red', marker='*', s=120, label='goal')
    names = list(space.dims)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_zlabel(names[2])
    ax.set_title('rollouts with the tool frame (x red, y green, z blue)')
    ax.legend(loc='upper left', fontsize=7)


def _draw_angles(ax, space, demos, rollouts, duration: float) -> None:
    """Draw the angle (deg) to the goal orientation over time: demonstrations, rollouts."""
    from cvf_ros.learning import rotations

    for i, d in enumerate(demos):
        if d.orientations is not None:
            angle = rotations.angle_between(d.orientations, space.goal_orientation)
            ax.plot(d.times - d.times[0], np.degrees(angle), 'k-', lw=0.8,
                    label='demonstrations' if i == 0 else None)
    for k, r in enumerate(rollouts):
        angle = np.linalg.norm(space.rotation_vectors(r.positions), axis=1)
        ax.plot(r.times, np.degrees(angle), '-', color='tab:orange', lw=1.0,
                label='rollouts' if k == 0 else None)
    ax.set_xlim(0.0, 3.0 * duration)
    ax.set_xlabel('time (s)')
    ax.set_ylabel('angle to the goal orientation (deg)')
    ax.legend(fontsize=7)


def _save(fig, path: str, title: str, width: int, dpi: int = 100) -> str:
    """Title (a field's summary is one long line: wrapped to ``width``), write, close."""
    import matplotlib.pyplot as plt
    if title:
        fig.suptitle(textwrap.fill(title, width), fontsize='medium')
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
