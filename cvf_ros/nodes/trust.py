"""
What the nodes need for trusted models and bounded input: keys, size limits, who published.

The ``model`` and ``demonstrations`` subscriptions take the serialized message (rclpy's
``raw=True``: one copy of the CDR bytes into Python), so a message above its limit is refused
from its length, or from the pose count in its first bytes, before it is deserialized into
Python objects, decoded or admitted.
"""

import struct
import time
from typing import Optional

from cvf_ros.learning import model_file
from cvf_ros.learning.signing import KeyFileError, load_key, ModelKey

# The largest model the trainer is sized for: 32 dimensions, 300 random features; a bigger
# model needs a larger max_model_bytes on the policies.
LARGEST_MODEL = {'n_dims': 32, 'n_features': 300}
DEFAULT_MAX_MODEL_BYTES = model_file.largest_model_bytes(**LARGEST_MODEL)
# CDR framing of a std_msgs/UInt8MultiArray around its data: encapsulation, an empty layout and
# the sequence length (16 bytes), with room for a small layout.
MODEL_MESSAGE_FRAMING = 256
DEFAULT_MAX_DEMONSTRATION_POSES = 100000     # 100 s at 1 kHz


def key_or_exit(node, path: str) -> Optional[ModelKey]:
    """Load the key file ``path`` ('' = none); on a bad key log why and exit(2)."""
    try:
        key = load_key(path)
    except KeyFileError as error:
        node.get_logger().fatal(f'invalid model_key_file: {error}')
        raise SystemExit(2) from None
    if key is not None:
        node.get_logger().info(f'models are signed with key {key.key_id} ({path})'
                               if key.can_sign else
                               f'only models signed with key {key.key_id} ({path}) are used')
    return key


def path_pose_count(raw: bytes) -> int:
    """
    Return the number of poses of a serialized nav_msgs/Path, read from its first bytes.

    CDR: a 4-byte encapsulation header (byte 1 odd: little endian), then the header's stamp
    (int32, uint32), frame_id (uint32 length with its NUL, the characters) and, aligned to 4
    bytes from the end of the encapsulation, the uint32 length of ``poses``.

    :raises ValueError: the bytes are too short to hold it.
    """
    if len(raw) < 16:
        raise ValueError(f'a Path message of {len(raw)} bytes is truncated')
    order = '<' if raw[1] & 1 else '>'
    (length,) = struct.unpack_from(order + 'I', raw, 4 + 8)
    offset = 8 + 4 + length
    offset += -offset % 4
    if 4 + offset + 4 > len(raw):
        raise ValueError(f'a Path message of {len(raw)} bytes is truncated')
    return struct.unpack_from(order + 'I', raw, 4 + offset)[0]


def publishers_of(node, topic: str) -> str:
    """
    Name the publishers of ``topic`` for a log line.

    rclpy's message info carries no publisher id (Jazzy: timestamps and sequence numbers only),
    so a refused message is attributed to the one publisher there is, or to the candidates.
    """
    try:
        names = sorted({(info.node_namespace.rstrip('/') + '/' + info.node_name)
                        for info in node.get_publishers_info_by_topic(topic)})
    except Exception:   # graph queries can fail while the context shuts down
        return 'an unknown publisher'
    if not names:
        return 'a publisher that has left'
    # Until a participant's discovery info arrives, rmw reports its node as unknown.
    names = ['(a node whose name DDS has not announced yet)' if '_NODE_NAME_UNKNOWN_' in name
             else name for name in names]
    if len(names) == 1:
        return f'publisher {names[0]}'
    return 'one of the publishers ' + ', '.join(names) + ' (DDS does not say which)'


class RefusalLog:
    """
    One warning per refusal, at most one per ``period`` per kind; the rest are counted.

    :param log: the logger's ``warn``.
    :param period: seconds between two warnings of the same kind.
    """

    def __init__(self, log, period: float = 2.0):
        self._log = log
        self._period = period
        self._last = {}       # kind -> (monotonic time warned, refusals since)

    def refuse(self, kind: str, message) -> bool:
        """Warn ``message()`` (built only when warned) unless ``kind`` was warned just now."""
        now = time.monotonic()
        last, since = self._last.get(kind, (-float('inf'), 0))
        if now - last < self._period:
            self._last[kind] = (last, since + 1)
            return False
        more = f' ({since} more refused since the last warning)' if since else ''
        self._log(message() + more)
        self._last[kind] = (now, 0)
        return True
