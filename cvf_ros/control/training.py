"""
A retrain: fit a field on a snapshot of the demonstrations, save it atomically, report.

:class:`ModelTrainer` runs one fit at a time (a second request meanwhile is answered "busy"),
never raises out of :meth:`ModelTrainer.retrain` (the answer says what failed and the previous
model stays), and writes ``model_path`` so that a kill at any moment leaves the old file or the
new one, never a part (temporary files of an interrupted write are removed by
:meth:`ModelTrainer.remove_stale_temporaries`).

A new fit goes through the gate of :mod:`~cvf_ros.control.gate` before it is saved: refused
(invalid, or much worse than the current model on the new fit's demonstrations), it is neither
saved nor published and the answer gives both scores. Each model carries its frame, dims and
the demonstrations' peak speed and acceleration in its annotations
(:func:`~cvf_ros.control.speed_limits.demonstrated_peaks`), so a policy can check its limits.
With the orientation axes ``rx, ry, rz`` in the buffer's dims the field is fitted on the pose
states of :mod:`~cvf_ros.learning.pose_space` (:func:`~cvf_ros.learning.pose_space.
fit_pose_field`), and its annotations also rebuild that space (goal orientation, scale) and
give the peak angular speed and acceleration.
:meth:`ModelTrainer.cancel` ends a running fit at its next progress step (a node shutting
down does not wait for a long fit).

With a signing key, every model it saves and publishes is signed with a model counter that only
grows (kept in ``<model_path>.counter``, written before the model, so a model once published is
never outnumbered by a later one after a restart), and a saved model is taken back after a
restart only if its signature verifies. A fit the gate refuses takes no counter.
"""

from dataclasses import dataclass
import os
import threading
import time
from typing import Callable, List, Optional, Sequence

from cvf_ros.control.demonstration_buffer import DemonstrationBuffer, one_line
from cvf_ros.control.gate import judge
from cvf_ros.control.speed_limits import demonstrated_peaks
from cvf_ros.learning import model_file
from cvf_ros.learning.cone_program import SolverError
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.model_file import write_atomically
from cvf_ros.learning.pose_space import fit_pose_field, PoseSpace
from cvf_ros.learning.signing import (counter_path, ModelCounter, ModelKey, sign_model,
                                      verify_model)

# Rejection reasons listed in full in a retrain answer; the rest are only counted.
MAX_REASONS_IN_ANSWER = 20


@dataclass(frozen=True)
class RetrainResult:
    """
    The answer of one retrain.

    :param success: whether a new model was fitted (and saved, with a model path).
    :param message: one line: the fit's summary or why it failed, and the rejections.
    :param data: the new model file's bytes (to publish), None on failure.
    """

    success: bool
    message: str
    data: Optional[bytes] = None


class RetrainCancelled(Exception):
    """The fit was cancelled (the node is shutting down)."""


def _states_of(model, demos) -> Optional[list]:
    """Return pose demonstrations as states of ``model``'s space (None: not an orientation one)."""
    if model is None:
        return None
    try:
        space = PoseSpace.from_annotations(model.annotations, int(model.n_dims_))
        return space.encode(demos) if space.has_orientation else None
    except (ValueError, TypeError):   # another kind of model: the gate judges on its own
        return None


def rejection_notes(rejected: Sequence[str], count: int) -> str:
    """Return '; rejected N: r1 | r2 ...' for an answer ('' if nothing was rejected)."""
    if not rejected:
        return ''
    notes = f'; rejected {count}: ' + ' | '.join(rejected[:MAX_REASONS_IN_ANSWER])
    more = count - MAX_REASONS_IN_ANSWER
    return notes + (f' | and {more} more' if more > 0 else '')


class ModelTrainer:
    """
    Fits fields on the demonstrations of a buffer; see the module docstring.

    :param buffer: where the demonstrations come from.
    :param model_path: where each new model file is written; '' keeps it in memory only.
    :param write_delay: seconds to wait inside each model write, after the new bytes are in
        the temporary file and before it replaces ``model_path`` (lets a test kill the process
        mid-write); 0 in normal use.
    :param progress: called with progress messages of the fit.
    :param key: sign every model with this (private) key; None: models are not signed.
    :param max_error: the gate's largest velocity error of a valid fit.
    :param max_ratio: how many times the current model's error a new fit may have (0: no
        comparison); both attributes may be changed between retrains.
    :param fit_server: a :class:`~cvf_ros.control.fit_process.FitServer` to fit in (a node's
        trainer: the fit then has its own process); None: fits run in the calling thread.
    """

    def __init__(self, buffer: DemonstrationBuffer, model_path: str = '',
                 write_delay: float = 0.0, progress: Optional[Callable[[str], None]] = None,
                 key: Optional[ModelKey] = None, max_error: float = 0.95,
                 max_ratio: float = 1.5, fit_server=None):
        self.buffer = buffer
        self.model_path = model_path
        self.write_delay = float(write_delay)
        self.max_error = float(max_error)
        self.max_ratio = float(max_ratio)
        self.field: Optional[ContractingVectorField] = None   # the last good model
        self.last_result: Optional[RetrainResult] = None
        self._progress = progress or (lambda message: None)
        self._busy = threading.Lock()
        self.key = key
        self.counter = ModelCounter(counter_path(model_path)) if key is not None else None
        self._cancelled = threading.Event()
        self.fit_server = fit_server

    @property
    def busy(self) -> bool:
        """Whether a fit is running."""
        return self._busy.locked()

    def wait_idle(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a running fit to end; return whether none runs."""
        if not self._busy.acquire(timeout=timeout):
            return False
        self._busy.release()
        return True

    def cancel(self) -> None:
        """Make a running fit (and any later one) stop at its next progress step."""
        self._cancelled.set()

    def _check_cancelled(self) -> None:
        if self._cancelled.is_set():
            raise RetrainCancelled('cancelled: the node is shutting down')

    def _on_progress(self, message: str) -> None:
        self._check_cancelled()
        self._progress(message)

    def load_saved(self) -> Optional[bytes]:
        """
        Take the model already at ``model_path`` as the current one (after a restart).

        :returns: its bytes to publish, or None when there is no file.
        :raises Exception: the file is there but cannot be used (the reason).
        """
        if not self.model_path or not os.path.exists(self.model_path):
            return None
        if self.key is None:
            self.field = ContractingVectorField.load(self.model_path)
            return self.field.to_bytes()
        data = model_file.read(self.model_path)
        signed = verify_model(data, self.key)    # published as signed, byte for byte
        field = ContractingVectorField.from_bytes(data)
        self.counter.observe(signed.counter)
        self.field = field
        return data

    def remove_stale_temporaries(self) -> List[str]:
        """Delete temporary files left by a killed model write (never ``model_path``)."""
        if not self.model_path:
            return []
        directory = os.path.dirname(os.path.abspath(self.model_path))
        prefix = '.' + os.path.basename(self.model_path) + '.'
        try:
            names = [n for n in os.listdir(directory) if n.startswith(prefix)]
        except OSError:
            return []
        removed = []
        for name in names:
            try:
                os.unlink(os.path.join(directory, name))
                removed.append(name)
            except OSError:
                pass
        return removed

    def retrain(self, settings: dict) -> RetrainResult:
        """
        Fit with estimator ``settings`` on a snapshot of the buffer, unless a fit is running.

        Never raises: an unexpected error is the answer, and the previous model stays.
        """
        if not self._busy.acquire(blocking=False):
            return RetrainResult(False, 'busy: a retrain is already running')
        try:
            result = self._retrain(settings)
        except RetrainCancelled as error:
            result = RetrainResult(False, f'{error}; previous model kept')
        except Exception as error:  # never let a fit take the caller down
            result = RetrainResult(False, one_line(
                f'retrain failed unexpectedly: {type(error).__name__}: {error}; '
                'previous model kept'))
        finally:
            self._busy.release()
        self.last_result = result
        return result

    def _retrain(self, settings: dict) -> RetrainResult:
        snapshot = self.buffer.snapshot()
        notes = rejection_notes(snapshot.rejected, snapshot.n_rejected)
        kept = 'previous model kept' if self.field is not None else 'no model yet'
        if not snapshot.demos:
            return RetrainResult(False, f'no demonstrations held; {kept}{notes}')
        self._progress(f'fitting on {len(snapshot.demos)} demonstrations with {settings}')
        started = time.monotonic()
        try:
            if self.fit_server is not None:
                field, space, states = self.fit_server.fit(settings, snapshot.demos,
                                                           self.buffer.dims, self._on_progress,
                                                           self._check_cancelled)
            else:
                field = ContractingVectorField(progress=self._on_progress, **settings)
                field, space, states = fit_pose_field(field, snapshot.demos, self.buffer.dims)
        except (ValueError, SolverError) as error:
            return RetrainResult(False, one_line(f'fit failed: {error}; {kept}{notes}'))
        field.progress = None   # the model outlives this retrain: no callback into it
        field.annotations['frame_id'] = snapshot.frame_id
        field.annotations.update(demonstrated_peaks(states, space))
        verdict = judge(field, self.field, states, self.max_error, self.max_ratio,
                        _states_of(self.field, snapshot.demos))
        if not verdict.accepted:
            return RetrainResult(False, one_line(
                f'not published: {verdict.text}; {kept} (still published and saved); the '
                f'refused fit: {field.summary()}{notes}'))
        data = field.to_bytes()
        signed = ''
        if self.key is not None:
            try:
                counter = self.counter.advance()   # persisted before any model carries it
            except OSError as error:
                return RetrainResult(False, one_line(
                    f'fitted, but cannot write the model counter {self.counter.path}: {error}; '
                    f'{kept}'))
            data = sign_model(data, self.key, counter)
            signed = f', signed (model counter {counter})'
        saved = ''
        if self.model_path:
            try:
                write_atomically(self.model_path, data, before_replace=self._before_replace)
            except OSError as error:
                return RetrainResult(False, one_line(
                    f'fitted, but cannot write {self.model_path}: {error}; {kept}'))
            saved = f', saved to {self.model_path}'
        self.field = field
        elapsed = time.monotonic() - started
        return RetrainResult(True, one_line(
            f'{field.summary()}; {verdict.text}; fitted in {elapsed:.2f} s{saved}, published '
            f'{len(data)} bytes on model{signed}{notes}'), data)

    def _before_replace(self) -> None:
        if self.write_delay > 0.0:
            time.sleep(self.write_delay)
