"""
Which frame the policy's poses and goals must be in, and telling the user once when they are not.

There is no tf2 here: a pose is used only if it is already in the model's frame. The frame
required is the ``frame_id`` parameter when set, else the frame the model was trained in (its
``frame_id`` annotation); a model that names no frame (made before models carried one) and an
empty parameter accept any frame. A refused frame is reported once per (what, frame, expected)
and counted after that, so a stream of wrong-frame poses costs one log line, not one a pose.
"""

from typing import Dict, Optional, Tuple

MAX_PAIRS = 100    # distinct refusals remembered (random frame names must not grow this)


class FrameGate:
    """
    Frame checks of the policy's inputs; see the module docstring.

    :param required: the ``frame_id`` parameter ('' = the model's frame).
    """

    def __init__(self, required: str = ''):
        self.required = required
        self.refused: Dict[Tuple[str, str, str], int] = {}

    def expected(self, model) -> str:
        """Return the frame inputs must be in with ``model`` in use ('' = any)."""
        if self.required:
            return self.required
        return str(getattr(model, 'frame_id', '') or '') if model is not None else ''

    def check(self, what: str, frame: str, model) -> Tuple[bool, Optional[str]]:
        """
        Decide whether ``what`` ('pose' or 'goal') in ``frame`` may be used with ``model``.

        :returns: ``(accepted, message)``: the message is set the first time a frame is
            refused (log it), None otherwise.
        """
        expected = self.expected(model)
        if not expected or frame == expected:
            return True, None
        key = (what, frame, expected)
        count = self.refused.get(key)
        if count is not None:
            self.refused[key] = count + 1
            return False, None
        if len(self.refused) >= MAX_PAIRS:
            self.refused.clear()
        self.refused[key] = 1
        source = ('the frame_id parameter' if self.required
                  else 'the frame the model was trained in')
        return False, (f'ignoring every {what} in frame {frame!r}: {expected!r} is {source}; '
                       f'there is no tf2 here, so publish {what}s in {expected!r} (said once; '
                       'the count is on /diagnostics)')

    def summary(self) -> str:
        """Return one line counting the refusals so far ('' when none)."""
        return ', '.join(f'{count} {what}s in {frame!r} (expected {expected!r})'
                         for (what, frame, expected), count in self.refused.items())
