"""
Model admission: a field may command only after it was built and checked completely.

A model comes as a file, as the bytes of one (the ``model`` topic) or as a field object; it is
refused, with the reason, if it cannot be decoded (corrupt, truncated, another format version),
was trained on other axes or in another frame, or does not give a finite velocity of the right
shape near its goal. An admitted model is an immutable :class:`AdmittedModel` swapped in by one
reference assignment, so a reader never sees a half-built one, and a refused model leaves the
current one in use.

With a key (``cvf_ros.learning.signing``), model bytes are also refused, before they are
decoded, unless they are signed with that key and their model counter is newer than that of
the model in use (:class:`UntrustedModel`): a forged model and a replayed old one are refused
alike. The same model again (same signed content) is no change.
"""

from dataclasses import dataclass
import threading
from typing import Optional, Sequence

from cvf_ros.control.closed_loop import HybridLoop
from cvf_ros.learning import model_file
from cvf_ros.learning.fast_eval import FieldEvaluator
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.model_file import ModelFileError
from cvf_ros.learning.pose_space import PoseSpace
from cvf_ros.learning.signing import ModelKey, SignatureError, SignedModel, verify_model
import numpy as np


# A goal moved farther than this many length scales (the demonstrations' RMS distance from their
# goal) from the model's own is warned about: the robot is then far from the moved motion.
FAR_GOAL = 3.0


class AdmissionError(ValueError):
    """A model that may not command; the message says why."""


class UntrustedModel(AdmissionError):
    """A model not signed by the configured key, or older than the model in use (a replay)."""


def check_signature(data: bytes, key: ModelKey) -> SignedModel:
    """Verify model bytes against ``key``; raise UntrustedModel with the reason."""
    try:
        return verify_model(data, key)
    except SignatureError as error:
        raise UntrustedModel(str(error)) from None


@dataclass(frozen=True)
class AdmittedModel:
    """
    Everything the command loop needs about one model, swapped as one reference.

    :param base: the field as loaded (its own attractor).
    :param field: the field in use (``base`` moved to the goal override, if any).
    :param goal: (n,) attractor of ``field``, a field state (position in the pose's unit; with
        orientation, zeros on the orientation axes).
    :param frame_id: the frame the model was trained in ('' if unknown).
    :param source: where it came from, for logs.
    :param loop: the closed loop around ``field`` (its own clock and mode: a new model or
        goal is a new start).
    :param space: the map between poses and ``field``'s states (with orientation: at the goal
        orientation in use; default the identity).
    """

    base: object
    field: object
    goal: np.ndarray
    frame_id: str
    source: str
    loop: HybridLoop
    space: PoseSpace = PoseSpace(())


def far_goal_note(model: AdmittedModel, unit: str = 'm') -> Optional[str]:
    """
    Say that ``model``'s attractor was moved far from its own goal; else None.

    The field moved to a goal is the demonstrated motion moved with it, so a shift of several
    times the motion's size leaves a robot where it was far from the motion: the field takes it
    to the goal, along paths it was not shown. A typo in a goal is the usual cause.
    """
    base = model.base
    scale = float(getattr(base, 'length_scale_', 0.0))
    shift = float(np.linalg.norm(model.goal - np.asarray(base.goal_, dtype=float)))
    if not scale > 0 or shift <= FAR_GOAL * scale:
        return None
    return (f"the attractor is {shift:.3g} {unit} from the model's own goal, "
            f'{shift / scale:.3g} times the size of the demonstrated motion ({scale:.3g} {unit} '
            'from its goal on average): the motion is moved with it, and from where the robot '
            'is the field takes it to the goal along paths it was not shown')


def summary(field) -> str:
    """Return one line describing ``field`` for logs (never raises)."""
    try:
        return field.summary()
    except Exception:
        return f'{getattr(field, "n_dims_", "?")}-D field'


def field_from_bytes(data: bytes) -> ContractingVectorField:
    """
    Decode the bytes of a model file; raise ModelFileError (a ValueError) with the reason.

    Whatever part of the decoder notices a bad blob (numpy's header parser raises TokenError on
    a flipped bit), the error is a ModelFileError.
    """
    data = bytes(data)
    try:
        return ContractingVectorField.from_bytes(data)
    except ModelFileError:
        raise
    except Exception as error:
        raise ModelFileError(f'corrupt model data ({len(data)} bytes): '
                             f'{type(error).__name__}: {error}') from None


def _check_near_goal(velocity, goal: np.ndarray, what: str) -> None:
    velocity = np.asarray(velocity, dtype=float).reshape(-1)
    if velocity.shape != goal.shape or not np.isfinite(velocity).all():
        raise AdmissionError(f'{what} gives {velocity.tolist()} near its goal')


def model_space(field, dims: Sequence[str]) -> PoseSpace:
    """
    Return the pose space of ``field`` commanded on ``dims``; raise AdmissionError if none fits.

    A model that names no dims (fitted through the Python API) is taken to be on ``dims``,
    which then must not name orientation: its orientation goal would be unknown.
    """
    annotations = getattr(field, 'annotations', None) or {}
    n_dims = int(getattr(field, 'n_dims_', len(dims)))
    try:
        if annotations.get('dims') is None:
            return PoseSpace.from_annotations({'dims': list(dims)}, n_dims)
        return PoseSpace.from_annotations(annotations, n_dims)
    except ValueError as error:
        raise AdmissionError(str(error)) from None


def admit(field, dims: Sequence[str], frame_id: str = '', goal: Optional[np.ndarray] = None,
          closed_loop: bool = True, source: str = '',
          goal_orientation: Optional[np.ndarray] = None) -> AdmittedModel:
    """
    Check ``field`` against the axes and frame it must command, and build everything it needs.

    :param field: a fitted ContractingVectorField (or an object with its interface).
    :param dims: the axis names the caller commands, e.g. ``['x', 'y']``.
    :param frame_id: the frame the caller commands in; '' accepts any.
    :param goal: (k,) position to move the attractor to (the position axes of ``dims``), or
        None for the model's own.
    :param closed_loop: build the globally convergent loop (else the learned field alone).
    :param source: where the model came from, for logs.
    :param goal_orientation: (4,) unit quaternion to turn the goal to (a model with
        orientation; ignored without), or None for the model's own.
    :raises AdmissionError: the reason the model may not command.
    """
    dims = list(dims)
    annotations = getattr(field, 'annotations', None) or {}
    model_dims = annotations.get('dims')
    if model_dims is not None and list(model_dims) != dims:
        raise AdmissionError(f'the model was trained on dims {list(model_dims)}, this node '
                             f'commands dims {dims}')
    n_dims = int(getattr(field, 'n_dims_', len(dims)))
    if n_dims != len(dims):
        raise AdmissionError(f'the model has {n_dims} dimensions, dims is {dims}')
    model_frame = str(annotations.get('frame_id', '') or '')
    if frame_id and model_frame and model_frame != frame_id:
        raise AdmissionError(f'the model was trained in frame {model_frame!r}, this node '
                             f'commands in frame {frame_id!r}')
    space = model_space(field, dims)
    if goal_orientation is not None:
        space = space.with_goal_orientation(goal_orientation)
    active = field if goal is None else field.with_goal(space.goal_state(goal))
    goal = np.asarray(active.goal_, dtype=float).reshape(-1)
    try:
        fast = FieldEvaluator(active, threads=1).one
    except Exception:   # a model the fast path does not know: the field itself serves
        fast = active
    # One evaluation both checks the model works and warms it up before a tick uses it.
    probe = np.asarray(fast(goal + 1e-3), dtype=float).reshape(-1)
    expected = np.asarray(active(goal + 1e-3), dtype=float).reshape(-1)
    _check_near_goal(probe, goal, 'the model')
    if not np.allclose(probe, expected, rtol=1e-9, atol=1e-12 * (1 + abs(expected).max())):
        fast = active   # the fast evaluator disagrees: use the field itself
    global_field = None
    if closed_loop:
        global_field = active.global_field()
        _check_near_goal(global_field.corrected(goal + 1e-3), goal, 'the corrected field')
    return AdmittedModel(base=field, field=active, goal=goal, space=space, frame_id=model_frame,
                         source=source, loop=HybridLoop(active, global_field, fast=fast))


class ModelSlot:
    """
    The model in use and the goal override, changed only by complete swaps.

    :attr:`current` is read without a lock (one reference); swaps are serialised by a lock so
    that a goal change and a model arriving at the same time cannot lose one another.

    :param dims: axis names commanded.
    :param frame_id: required frame ('' accepts any).
    :param closed_loop: build the globally convergent loop for each model.
    :param key: model bytes must be signed with this key (None: no signature is checked).
    :param keep_goal: a goal override applies to models swapped in later too (else a swap
        drops it and the new model brings its own goal).
    """

    def __init__(self, dims: Sequence[str], frame_id: str = '', closed_loop: bool = True,
                 key: Optional[ModelKey] = None, keep_goal: bool = True):
        self.dims = list(dims)
        self.frame_id = frame_id
        self.closed_loop = closed_loop
        self.key = key
        self.keep_goal = keep_goal
        self.current: Optional[AdmittedModel] = None
        self.signed: Optional[SignedModel] = None   # the signature of ``current``, with a key
        self.goal_override: Optional[np.ndarray] = None
        self.goal_orientation: Optional[np.ndarray] = None   # (4,) override, with orientation
        self._lock = threading.Lock()

    def _keeping(self) -> str:
        return 'the current model' if self.current is not None else 'no model'

    def install(self, field, source: str, signed: Optional[SignedModel] = None) -> AdmittedModel:
        """
        Admit ``field`` (at the goal override, if any) and swap it in; raise if refused.

        :param signed: its verified signature (with a key: refused unless newer than the one
            in use). A field object handed in directly is trusted as the caller's own.
        """
        with self._lock:
            if signed is not None:
                self._check_newer(signed)
            # Without keep_goal a swap drops the override; a goal sent before the first model
            # still applies to it.
            keep = self.keep_goal or self.current is None
            goal = self.goal_override if keep else None
            turn = self.goal_orientation if keep else None
            model = admit(field, self.dims, self.frame_id, goal, self.closed_loop, source, turn)
            self.goal_override, self.goal_orientation = goal, turn
            self.current = model   # the one assignment a reader can observe
            self.signed = signed
        return model

    def _check_newer(self, signed: SignedModel) -> None:
        running = self.signed
        if running is None or self.current is None or signed.counter > running.counter:
            return
        if signed.counter == running.counter and signed.digest != running.digest:
            raise UntrustedModel(f'its model counter {signed.counter} is that of the model in '
                                 'use but its content differs')
        raise UntrustedModel(f'its model counter {signed.counter} is not newer than '
                             f'{running.counter} of the model in use (a replayed old model)')

    def is_current(self, signed: SignedModel) -> bool:
        """Whether ``signed`` is the model already in use (the same signed content)."""
        running = self.signed
        return running is not None and self.current is not None and running == signed

    def install_bytes(self, data: bytes, source: str) -> Optional[AdmittedModel]:
        """
        Verify (with a key), decode and :meth:`install` model-file bytes.

        :returns: the model now in use, or None when these bytes are the model already in use.
        :raises ValueError: the reason (UntrustedModel for a signature or counter refusal).
        """
        if self.key is None:
            return self.install(field_from_bytes(data), source)
        signed = check_signature(data, self.key)
        if self.is_current(signed):
            return None
        with self._lock:
            self._check_newer(signed)   # refused before decoding; checked again when swapping
        return self.install(field_from_bytes(data), source, signed)

    def load(self, path: str):
        """Load the model file at ``path`` and swap it in; return (ok, message)."""
        try:
            model = self.install_bytes(model_file.read(path), f'from {path}')
        except Exception as error:   # ModelFileError, AdmissionError, anything from a bad file
            return False, f'cannot use model {path}: {error}; keeping {self._keeping()}'
        if model is None:
            return True, f'model {path} is the one in use'
        return True, f'model loaded from {path}: {summary(model.base)}'

    def move_goal(self, goal: np.ndarray,
                  orientation: Optional[np.ndarray] = None) -> Optional[AdmittedModel]:
        """
        Move the attractor to ``goal`` (k,), now and for models installed later.

        :param goal: the goal position on the position axes of the dims.
        :param orientation: (4,) unit quaternion of the goal, for models with orientation (None:
            keep the orientation goal in use).

        :returns: the model now in use at the new goal, or None when there is no model yet.
        :raises ValueError: the current model cannot be moved there (it stays in use).
        """
        with self._lock:
            self.goal_override = np.asarray(goal, dtype=float).reshape(-1)
            if orientation is not None:
                self.goal_orientation = np.asarray(orientation, dtype=float).reshape(4)
            model = self.current
            if model is None:
                return None
            self.current = admit(model.base, self.dims, self.frame_id, self.goal_override,
                                 self.closed_loop, model.source, self.goal_orientation)
            return self.current
