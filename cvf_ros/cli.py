"""
The ``cvf`` command line: train, benchmark and plot contracting vector fields.

::

    cvf train --lasa SHAPE [--demos 0,1,2,3] [--kernel curl_free|gaussian_separable] --out MODEL
    cvf train --bag BAG [--bag BAG ...] --topic TOPIC [--dims x,y,z] [--frame-id F] --out MODEL
    cvf benchmark [--shapes Angle,CShape,GShape,JShape_2] [--json OUT] [--speed]
    cvf benchmark --convergence [--shapes all] [--json OUT]
    cvf benchmark --pick-place [--orientation [--seeds 0,1,2]] [--shapes lift,swerve,pause,stop]
        [--json OUT]
    cvf benchmark --motions [--orientation] [--shapes arc-0,arc-rest] [--json OUT]
    cvf benchmark --pushes [--shapes arc-0,pick-place-lift] [--json OUT]
    cvf benchmark --protocols [--set defaults|tube|learning|dmp] [--shapes S1,S2] [--seeds 0,1]
                  [--jobs N] [--json OUT]
    cvf plot MODEL [--lasa SHAPE | --bag BAG --topic TOPIC] --out FIGURE.png

``--key KEY`` (train, plot): an Ed25519 key (docs/security.md); train signs the model with it,
plot refuses a model that is not signed with it.

Progress goes to stderr, results to stdout. Exit status 0 on success, 2 on bad input, 130
after Ctrl-C.

A trained model carries its frame (``--frame-id``, or the bags' ``header.frame_id``), its dims
and the demonstrations' peak speed and acceleration, which the policy node checks against its
limits. ``--dims`` that leave out an axis along which the demonstrations move are refused
(the motion would be dropped), as the trainer node refuses such demonstrations. ``--dims
x,y,z,rx,ry,rz`` (orientation axes last) learns the pose: position and orientation
(:mod:`cvf_ros.learning.pose_space`), the model's annotations giving the goal orientation and
scale that rebuild its state space, and the peak angular speed and acceleration; a
demonstration with a quaternion that is not a rotation is then rejected with the reason.
"""

import argparse
import gc
import os
import sys
import time

DEFAULT_BAG_DIMS = 'x,y,z'


def _bag_dims(args) -> list:
    """Return the axes ``--dims`` takes from a bag (default x, y, z)."""
    return _csv(args.dims or DEFAULT_BAG_DIMS)


def _state_dims(demos) -> int:
    """Return the dimension of the field's state: positions, and 3 for an orientation."""
    return demos[0].n_dims + (3 if demos[0].orientations is not None else 0)


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _csv(text: str) -> list:
    return [part.strip() for part in text.split(',') if part.strip()]


def _add_settings(parser: argparse.ArgumentParser) -> None:
    """Add a flag for each estimator setting (cvf_ros.learning.settings), its default kept."""
    from cvf_ros.learning.settings import SETTINGS
    for setting in SETTINGS:
        default = setting.default
        shown = ('chosen from the data' if default is None and setting.unset_below == 0.0
                 else setting.parameter_default)
        options = {'choices': setting.choices} if setting.choices else {'type': setting.kind}
        parser.add_argument('--' + setting.name.replace('_', '-'),
                            default=setting.parameter_default if setting.choices else default,
                            help=f'{setting.text} (default: {shown})', **options)


def _demo_indices(text: str, count: int) -> list:
    """Return the distinct demonstration indices of ``--demos`` (e.g. '0,1,2'); ValueError."""
    try:
        index = [int(part) for part in text.split(',')]
    except ValueError:
        raise ValueError(f'--demos must be comma-separated integers, got {text!r}') from None
    bad = [i for i in index if not 0 <= i < count]
    if bad:
        raise ValueError(f'--demos {bad} out of range 0..{count - 1}')
    if len(set(index)) < len(index):
        raise ValueError(f'--demos {text!r} names a demonstration twice')
    return index


def _load_demos(args) -> list:
    if getattr(args, 'lasa', None):
        if getattr(args, 'bag', None):
            raise ValueError('give --lasa SHAPE or --bag BAG, not both')
        if getattr(args, 'dims', None) is not None:
            raise ValueError('--dims picks axes from a bag; LASA shapes are 2-D (x, y)')
        from cvf_ros.data.lasa import load_lasa
        demos = load_lasa(args.lasa)
        if getattr(args, 'demos', None) is not None:
            index = _demo_indices(args.demos, len(demos))
            demos = [demos[i] for i in index]
        return demos
    if getattr(args, 'bag', None):
        from cvf_ros.data.axes import AXES
        from cvf_ros.data.bags import off_axis_rejection, read_bag_demonstrations
        from cvf_ros.learning.demonstrations import (Demonstration, end_spread_note, rest_note,
                                                     without_still)
        from cvf_ros.learning.pose_space import learned_states, ORIENTATION_AXES, split_dims
        if not args.topic:
            raise ValueError('--bag needs --topic')
        dims = _bag_dims(args)
        index, orientation = split_dims(dims)
        index = list(index)
        demos = []
        for bag in args.bag:
            # All three axes, so motion along an axis left out of --dims is seen, not dropped.
            axes = AXES + ORIENTATION_AXES if orientation else AXES
            ignored = []
            found, rejected = read_bag_demonstrations(bag, args.topic, dims=axes,
                                                      ignored=ignored)
            for reason in rejected:
                _say(f'[cvf] {bag}: rejected {reason}')
            for note in ignored:
                _say(f'[cvf] {bag}: {note}')
            for demo in found:
                reason = off_axis_rejection(demo.positions, [AXES[i] for i in index])
                if reason is not None:
                    raise ValueError(f'{bag}: {demo.name}: {reason}')
                note = rest_note(demo, f'{bag}: {demo.name}')
                if note is not None:
                    _say(f'[cvf] warning: {note}')
                # Named with the bag, so what is said of it below tells which bag it is in.
                demos.append(Demonstration(
                    demo.positions[:, index], demo.times, name=f'{bag}: {demo.name}',
                    orientations=demo.orientations if orientation else None))
        if not demos:
            raise ValueError(f'no usable demonstration on {args.topic} in {args.bag}')
        # Judged against each other, on the axes learned: raises when none moves.
        demos, notes = without_still(demos)
        for note in notes:
            _say(f'[cvf] {note}')
        note = end_spread_note(demos, states=learned_states(dims, demos))
        if note is not None:
            _say(f'[cvf] warning: {note}')
        return demos
    raise ValueError('give --lasa SHAPE or --bag BAG --topic TOPIC')


def _frame_of(args) -> str:
    """Return the model's frame: --frame-id, checked against the bags' frames if any."""
    frame = args.frame_id or ''
    if not getattr(args, 'bag', None):
        return frame
    from cvf_ros.data.bags import bag_frames
    frames = []
    for bag in args.bag:
        frames += [f for f in bag_frames(bag, args.topic) if f not in frames]
    if len(frames) > 1:
        raise ValueError(f'the demonstrations on {args.topic} are in {len(frames)} frames '
                         f'{frames[:5]}: one model has one frame')
    if frames and frame and frames[0] != frame:
        raise ValueError(f'--frame-id {frame!r}, but the bags are in frame {frames[0]!r}')
    return frame or (frames[0] if frames else '')


def _served_line(annotations, orientation: bool) -> str:
    """Return how the policy node, at its default limits, serves a model with ``annotations``."""
    from cvf_ros.control.policy import served_limits
    from cvf_ros.control.speed_limits import served_text
    scale = served_limits(annotations, orientation=orientation)[0].time_scale
    peaks = (f'demonstrated peaks {annotations["peak_speed"]:.3g} m/s, '
             f'{annotations["peak_accel"]:.3g} m/s^2')
    if orientation:
        peaks += (f', {annotations["peak_angular_speed"]:.3g} rad/s, '
                  f'{annotations["peak_angular_accel"]:.3g} rad/s^2')
    advice = '' if scale >= 1.0 else (
        '; set its max_linear_accel' + (' and max_angular_accel' if orientation else '')
        + ' to what the robot can do')
    return f"{peaks}: at the policy's default limits {served_text(scale)}{advice}"


def _check_writable(path: str) -> None:
    """Refuse an output path that cannot be a file, before minutes of work are spent."""
    if os.path.isdir(path):
        raise ValueError(f'--out {path} is a directory: give a file name')


def cmd_train(args) -> int:
    from cvf_ros.control.speed_limits import demonstrated_peaks
    from cvf_ros.learning.field import ContractingVectorField
    from cvf_ros.learning.settings import estimator_settings
    from cvf_ros.learning.pose_space import fit_pose_field, PoseSpace

    start = time.perf_counter()
    _check_writable(args.out)
    demos = _load_demos(args)
    frame = _frame_of(args)
    dims = _bag_dims(args) if getattr(args, 'bag', None) else None
    n_dims = _state_dims(demos)
    _say(f'[cvf] {len(demos)} demonstrations, {sum(d.n_samples for d in demos)} samples, '
         f'{n_dims}-D')
    field = ContractingVectorField(**estimator_settings(vars(args), source='flag'),
                                   progress=lambda m: _say('[cvf] ' + m))
    if dims is None:
        field.fit(demos)
        space, states = PoseSpace(()), demos
    else:
        field, space, states = fit_pose_field(field, demos, dims)
    field.progress = None
    field.annotations['frame_id'] = frame
    field.annotations.update(demonstrated_peaks(states, space))
    if dims is not None:          # poses from a bag, in metres: say what the policy will do
        _say('[cvf] ' + _served_line(field.annotations, space.has_orientation))
    if not frame:
        _say('[cvf] the model names no frame (give --frame-id): a policy takes poses in any '
             'frame with it')
    if args.key:
        from cvf_ros.learning.signing import ModelKey, write_signed
        counter = write_signed(args.out, field.to_bytes(), ModelKey(args.key))
        _say(f'[cvf] signed with {args.key} (model counter {counter})')
    else:
        field.save(args.out)
    _say(f'[cvf] saved {args.out} in {time.perf_counter() - start:.2f} s')
    print(field.summary())
    return 0


def _print_and_save(table: str, rows, json_path) -> int:
    """Print a survey's table; write its rows as JSON when asked."""
    import json

    print(table)
    if json_path:
        with open(json_path, 'w') as handle:
            json.dump(rows, handle, indent=2)
        _say(f'[cvf] wrote {json_path}')
    return 0


def _seeds(text: str) -> list:
    """Return the integers of a comma-separated ``--seeds``; ValueError if there are none."""
    try:
        seeds = [int(s) for s in _csv(text)]
    except ValueError:
        seeds = []
    if not seeds:
        raise ValueError(f'--seeds must be comma-separated integers, got {text!r}')
    return seeds


def cmd_benchmark(args) -> int:
    modes = [flag for flag, on in (('--speed', args.speed), ('--pick-place', args.pick_place),
                                   ('--convergence', args.convergence),
                                   ('--protocols', args.protocols),
                                   ('--motions', args.motions), ('--pushes', args.pushes)) if on]
    if len(modes) > 1:
        raise ValueError(f'choose one of --speed, --pick-place, --motions, --pushes, '
                         f'--convergence and --protocols, got {" ".join(modes)}')
    if not args.protocols and (args.set != 'defaults' or args.jobs != 1):
        raise ValueError('--set and --jobs apply to --protocols only')
    if args.orientation and not (args.pick_place or args.motions):
        raise ValueError('--orientation applies to --pick-place and --motions only')
    if args.seeds is not None and not (args.protocols or (args.orientation and args.pick_place)):
        raise ValueError('--seeds applies to --protocols and --pick-place --orientation only')
    if args.speed:
        from cvf_ros.evaluation.speed import main as speed_main
        return speed_main(json_path=args.json)
    surveyed = None if args.shapes in ('all', None) else _csv(args.shapes)
    if args.pick_place:
        from cvf_ros.evaluation import pick_place, pick_place_pose
        variants = (_csv(args.shapes) if args.shapes else list(
            pick_place_pose.VARIANTS if args.orientation else pick_place.VARIANTS))
        known = pick_place_pose.TURNED if args.orientation else pick_place.VARIANTS
        unknown = [v for v in variants if v not in known]
        if unknown:
            raise ValueError(f'--shapes for --pick-place are variants out of '
                             f'{", ".join(known)}, got {", ".join(unknown)}')
        if args.orientation and args.seeds is not None:
            rows = pick_place_pose.weight_survey(variants, _seeds(args.seeds),
                                                 progress=lambda m: _say('[cvf] ' + m))
            return _print_and_save(pick_place_pose.format_weight_survey(rows), rows, args.json)
        if args.orientation:
            results = pick_place_pose.run_benchmark(variants,
                                                    progress=lambda m: _say('[cvf] ' + m))
            table = (pick_place_pose.format_table(results) + '\n\nOrientation weight (CVF '
                     '6-D):\n\n' + pick_place_pose.format_weights(results))
            return _print_and_save(table, results, args.json)
        results = pick_place.run_benchmark(variants, progress=lambda m: _say('[cvf] ' + m))
        return _print_and_save(pick_place.format_table(results), results, args.json)
    if args.motions and args.orientation:
        from cvf_ros.evaluation import motion_families_pose
        results = motion_families_pose.run_pose_motions(
            _csv(args.shapes) if args.shapes else None, progress=lambda m: _say('[cvf] ' + m))
        return _print_and_save(motion_families_pose.format_results(results), results, args.json)
    if args.motions:
        from cvf_ros.evaluation.motion_families import format_results, run_motions
        results = run_motions(_csv(args.shapes) if args.shapes else None,
                              progress=lambda m: _say('[cvf] ' + m))
        return _print_and_save(format_results(results), results, args.json)
    if args.pushes:
        from cvf_ros.evaluation import pushes
        results = pushes.run_pushes(_csv(args.shapes) if args.shapes else None,
                                    progress=lambda m: _say('[cvf] ' + m))
        return _print_and_save(pushes.format_results(results), results, args.json)
    if args.convergence:
        from cvf_ros.evaluation.convergence_survey import format_survey, run_survey
        rows = run_survey(surveyed, progress=lambda m: _say('[cvf] ' + m))
        return _print_and_save(format_survey(rows), rows, args.json)
    if args.protocols:
        from cvf_ros.evaluation.protocol_survey import (format_protocol_survey, PROTOCOL_SETS,
                                                        run_protocol_survey)
        seeds = _seeds('0,1' if args.seeds is None else args.seeds)
        if surveyed == []:
            raise ValueError(f'--shapes must name at least one shape, got {args.shapes!r}')
        if args.jobs < 1:
            raise ValueError(f'--jobs must be >= 1, got {args.jobs}')
        if args.set not in PROTOCOL_SETS:
            raise ValueError(f'--set must be one of {", ".join(PROTOCOL_SETS)}, got {args.set!r}')
        rows = run_protocol_survey(surveyed, seeds, PROTOCOL_SETS[args.set],
                                   progress=lambda m: _say('[cvf] ' + m), jobs=args.jobs)
        return _print_and_save(format_protocol_survey(rows), rows, args.json)
    from cvf_ros.evaluation.benchmark import format_table, run_benchmark, write_json
    from cvf_ros.evaluation.benchmark import SHAPES
    shapes = _csv(args.shapes) if args.shapes else SHAPES
    results = run_benchmark(shapes, progress=lambda m: _say('[cvf] ' + m))
    print(format_table(results))
    if args.json:
        write_json(results, args.json)
        _say(f'[cvf] wrote {args.json}')
    return 0


def cmd_plot(args) -> int:
    from cvf_ros.evaluation.plotting import plot_field
    from cvf_ros.learning.field import ContractingVectorField

    from cvf_ros.learning.signing import load_key, read_verified

    field = ContractingVectorField.from_bytes(read_verified(args.model, load_key(args.key)))
    # matplotlib adds .png to a name without a suffix: say the file it writes.
    out = args.out if os.path.splitext(args.out)[1] else args.out + '.png'
    _check_writable(out)
    if args.bag and args.dims is None:
        args.dims = ','.join(field.annotations.get('dims') or ['x', 'y', 'z'][:field.n_dims_])
    demos = _load_demos(args) if (args.lasa or args.bag) else []
    if not demos:
        raise ValueError('cvf plot needs the demonstrations: --lasa SHAPE or --bag BAG --topic T')
    n_dims = _state_dims(demos)
    if n_dims != field.n_dims_:
        raise ValueError(f'the model is {field.n_dims_}-D, the demonstrations {n_dims}-D')
    plot_field(field, demos, out, title=f'{os.path.basename(args.model)}: {field.summary()}')
    _say(f'[cvf] wrote {out}')
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='cvf', description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)

    train = sub.add_parser('train', help='learn a field from LASA or rosbag2 demonstrations')
    train.add_argument('--lasa', help='LASA shape name, e.g. Angle')
    train.add_argument('--demos', help='LASA demonstrations to use, e.g. 0,1,2,3')
    train.add_argument('--bag', action='append', help='rosbag2 path (repeatable)')
    train.add_argument('--topic', help='bag topic: nav_msgs/Path or geometry_msgs/PoseStamped')
    train.add_argument('--dims', default=None, help='axes from the bag (default: x,y,z; '
                       'add rx,ry,rz for the orientation); an axis the demonstrations move '
                       'along cannot be left out')
    train.add_argument('--frame-id', default='', help='frame of the demonstrations, saved in '
                       "the model (default: the bags' header.frame_id)")
    train.add_argument('--out', required=True, help='model file to write')
    train.add_argument('--key', default='', help='Ed25519 private key: sign the model')
    _add_settings(train)
    train.set_defaults(func=cmd_train)

    bench = sub.add_parser('benchmark', help="the paper's LASA metrics table")
    bench.add_argument('--shapes', default=None,
                       help="comma-separated LASA shapes (default: the paper's four; with "
                            '--convergence: all 30; with --protocols: the other 26); with '
                            "--pick-place its variants, with --motions and --pushes the motions' "
                            'names')
    bench.add_argument('--json', help='write the results as JSON here')
    bench.add_argument('--speed', action='store_true', help='the speed benchmark instead')
    bench.add_argument('--pick-place', action='store_true',
                       help='the generated 3-D pick-to-place benchmark (--shapes: its variants)')
    bench.add_argument('--motions', action='store_true',
                       help='generated 3-D motions of other curves and recording conditions '
                            'than the pick-to-place, each from a held-out start (--shapes: '
                            'their names)')
    bench.add_argument('--orientation', action='store_true',
                       help='with --pick-place: the 6-D pick-to-place (position and the '
                            "wrist's orientation) and the orientation weight ablation; with "
                            '--motions: the motions with three wrist turns (--shapes: arc-pour '
                            '...)')
    bench.add_argument('--pushes', action='store_true',
                       help='push the rollout across the motion on its way and score its return '
                            'onto the demonstrated motion (--shapes: the motions)')
    bench.add_argument('--convergence', action='store_true',
                       help='count the starts that reach the goal on every LASA shape')
    bench.add_argument('--protocols', action='store_true',
                       help='test errors of the default and other fitting protocols on the 26 '
                            'LASA shapes outside the benchmark (--shapes, --seeds)')
    bench.add_argument('--seeds', default=None,
                       help='seeds for --protocols (default 0,1); with --pick-place '
                            '--orientation: the generator seeds of the orientation weight '
                            'survey (each with estimator seeds 0 and 1) instead of the '
                            'benchmark')
    bench.add_argument('--set', default='defaults',
                       help='protocols for --protocols: the defaults against other kernels, '
                            'all samples and the DMP (defaults), the contraction tube variants '
                            '(tube), the speed profile and goal pull ablation (learning), or '
                            'the default beside the DMP alone (dmp)')
    bench.add_argument('--jobs', type=int, default=1,
                       help='processes for --protocols (default 1; the rows are the same; each '
                            'inherits the one BLAS thread)')
    bench.set_defaults(func=cmd_benchmark)

    plot = sub.add_parser('plot', help='PNG of a field with its demonstrations (3-D fields: '
                          'a 3-D view and the three plane projections)')
    plot.add_argument('model')
    plot.add_argument('--lasa')
    plot.add_argument('--demos')
    plot.add_argument('--bag', action='append')
    plot.add_argument('--topic')
    plot.add_argument('--dims', default=None,
                      help="axes from the bag (default: the model's dims, else x,y)")
    plot.add_argument('--out', required=True)
    plot.add_argument('--key', default='', help='Ed25519 key the model must be signed with')
    plot.set_defaults(func=cmd_plot)
    return parser


def main(argv=None) -> int:
    from cvf_ros.blas_threads import limit_blas_threads

    argv = sys.argv[1:] if argv is None else list(argv)
    # Before numpy is imported: then the variables alone limit it, and the workers inherit them.
    limit_blas_threads()
    starting = None
    if argv[:1] == ['train']:
        # The selection's candidates are fitted on worker processes: their fork server imports
        # the fitting modules while this process builds its parser (which imports them too)
        # and reads the demonstrations.
        from cvf_ros.learning.workers import start_workers
        starting = start_workers()
    try:
        return _run(build_parser().parse_args(argv))
    finally:
        if starting is not None:
            starting.join(timeout=30.0)
        # The interpreter's last collection at exit would walk every object the command left
        # (docs/speed.md: a noticeable part of a short fit's time); none of them holds anything
        # that must be closed.
        gc.freeze()


def _run(args) -> int:
    try:
        return args.func(args)
    except (ValueError, OSError) as error:   # bad input or path: one clear line, no traceback
        _say(f'cvf: error: {error}')
        return 2
    except RuntimeError as error:         # e.g. the solver failed
        _say(f'cvf: error: {error}')
        return 1
    except KeyboardInterrupt:             # Ctrl-C: nothing was written, no traceback
        _say('cvf: interrupted')
        return 130


if __name__ == '__main__':
    sys.exit(main())
