"""
The model file: a pickle-free ``.npz`` of arrays plus JSON metadata, with a format version.

``numpy.load(path, allow_pickle=False)`` reads it, so a file from another machine cannot run
code when loaded. Layout (format version 1):

- ``format_version``: int64 scalar;
- ``metadata``: a 0-d unicode array holding a JSON object (training settings, the fit report,
  the normalisation and free-form annotations such as ``dims`` and ``frame_id``);
- one array per learned quantity, listed with its expected dimensions in ``ARRAYS``, and the
  certified convergence region in ``OPTIONAL_ARRAYS``;
- in a signed file (see ``cvf_ros.learning.signing``) also ``model_counter`` (int64 scalar,
  grows with every model its signer makes) and ``signature`` (a 0-d unicode array naming the
  algorithm, the key and the signature of every other member). Readers that do not check
  signatures ignore both, so a signed file loads anywhere an unsigned one does.
"""

import hashlib

import io
import json
import os
import tempfile
import tokenize
import zipfile
import zlib

import numpy as np

FORMAT_VERSION = 1
MAGIC = 'cvf_ros.ContractingVectorField'
# Refused before anything is decompressed: a few KB of deflated zeros can claim gigabytes
# (a "zip bomb" on the model topic would otherwise exhaust a policy's memory). A 2-D LASA model
# is about 70 KB, n = 32 with D = 300 under 1 MB.
MAX_EXPANDED_BYTES = 64 * 2 ** 20

# name -> number of dimensions; shapes are cross-checked against the metadata on load.
ARRAYS = {
    'omega': 2,          # (D, n) frequencies, normalised coordinates
    'phase': 1,          # (D,)
    'theta': 1,          # (n_params,) full parameter vector
    'goal': 1,           # (n,) attractor, user units
    'equilibria': 2,     # (k, n) equilibria relative to the goal, normalised coordinates
}
# Arrays a file may lack (it then has no certified region: the corrected field applies).
OPTIONAL_ARRAYS = {
    'region_centres': 2,       # (K, n) certified balls, relative to the goal, normalised
    'region_radii': 1,         # (K,) their radii, normalised
    'region_equilibrium': 1,   # (K,) index of the equilibrium each ball converges to
    'region_scalars': 1,       # (2,) sample spacing, contraction margin
    'speed_centres': 2,        # (M, n) speed profile samples, relative to the goal, normalised
    'speed_ratios': 1,         # (M,) demonstrated / path-field speed there (without: s = 1)
    'speed_bandwidth': 1,      # (1,) the profile's kernel width, normalised
    'speed_slowness': 1,       # (1,) int: 1 = s averages slowness (1 / ratio); without: ratios
    'speed_tangents': 2,       # (M, n) unit path tangents at the centres (without: isotropic)
    'speed_across': 1,         # (1,) the kernel's width across the path, normalised
    'away_anchors': 2,         # (A, n) samples the away pull is zero near, normalised
    'away_scalars': 1,         # (5,) rate, near, far, goal ball radius, fade (older: (4,))
}


# The members a signature adds (zip member names, as numpy.savez writes them).
COUNTER_MEMBER = 'model_counter.npy'
SIGNATURE_MEMBER = 'signature.npy'
SIGNED_CONTENT_TAG = b'cvf_ros model file, signed content v1\0'


class ModelFileError(ValueError):
    """A model file or blob that cannot be used: corrupt, truncated, or of another version."""


def read_members(data: bytes) -> dict:
    """
    Return the zip members of model-file bytes, name -> bytes, in archive order.

    Refused (ModelFileError) before anything is decompressed when the members would expand to
    more than MAX_EXPANDED_BYTES, and when a name occurs twice (a reader could then see another
    member than the one a signature covered).
    """
    data = _as_bytes(data)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            infos = archive.infolist()
            _check_expanded(infos)
            names = [info.filename for info in infos]
            if len(set(names)) != len(names):
                raise ModelFileError('model data holds a member name twice: refused')
            return {info.filename: archive.read(info) for info in infos}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, RuntimeError,
            NotImplementedError, zlib.error) as error:   # (RuntimeError: an encrypted member)
        raise ModelFileError(f'corrupt or truncated model data: {error}') from None


def signed_content(members: dict) -> bytes:
    """
    Return the bytes a signature covers.

    A tag, then per member (sorted by name, the signature left out) its name and the SHA-256
    of its bytes.

    Independent of how the zip is laid out, so re-packing a file keeps its signature valid, and
    every member (arrays, metadata, counter, and any member a later version adds) is covered.
    """
    parts = [SIGNED_CONTENT_TAG]
    for name in sorted(members):
        if name == SIGNATURE_MEMBER:
            continue
        encoded = name.encode('utf-8')
        parts += [len(encoded).to_bytes(4, 'big'), encoded,
                  hashlib.sha256(members[name]).digest()]
    return b''.join(parts)


def npy_bytes(value) -> bytes:
    """Return the bytes of ``value`` as a ``.npy`` member (what numpy.savez writes)."""
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=False)
    return buffer.getvalue()


def read_npy(member: bytes):
    """Parse one ``.npy`` member (no pickles); ModelFileError if it is not one."""
    try:
        return np.lib.format.read_array(io.BytesIO(member), allow_pickle=False)
    except (ValueError, OSError, EOFError, SyntaxError, tokenize.TokenError) as error:
        raise ModelFileError(f'corrupt model member: {error}') from None


def with_members(members: dict, extra: dict) -> bytes:
    """Model-file bytes holding ``members`` then ``extra`` (name -> bytes), uncompressed."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, 'w', zipfile.ZIP_STORED) as archive:
        for name, value in list(members.items()) + list(extra.items()):
            archive.writestr(name, value)
    return buffer.getvalue()


def largest_model_bytes(n_dims: int, n_features: int, region_balls: int = 20000,
                        speed_centres: int = 600, equilibria: int = 16,
                        away_anchors: int = 1500, metadata_bytes: int = 64 * 1024) -> int:
    """
    Return an upper bound on the size of a signed model file, bytes (for a size limit).

    :param n_dims: n, the field's dimensions.
    :param n_features: D, its random features (a gaussian_separable field has D n parameters).
    :param region_balls: K, balls of the certified region (about 300 per demonstration of a
        few hundred samples measured; 20000 leaves room for long demonstrations).
    :param speed_centres: M, samples of the speed profile (``speed_profile.MAX_CENTRES``).
    :param equilibria: equilibria found besides the goal.
    :param away_anchors: A, anchors of the away pull (``away_pull.MAX_ANCHORS``).
    :param metadata_bytes: the JSON metadata (settings and fit report: a few KB).
    """
    n, D = int(n_dims), int(n_features)
    floats = (D * n + D + D * n + n + equilibria * n              # omega, phase, theta, goal, eq.
              + region_balls * (n + 2) + 2                        # region
              + speed_centres * (2 * n + 1) + 3                   # speed profile
              + away_anchors * n + 5)                             # away pull
    members = len(ARRAYS) + len(OPTIONAL_ARRAYS) + 4
    per_member = 128 + 2 * (46 + 32)     # .npy header, zip local and central entries
    signature = 1024
    return 8 * floats + members * per_member + metadata_bytes + signature


def _as_bytes(data) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ModelFileError(f'model data must be bytes, got {type(data).__name__}')
    data = bytes(data)
    if not data:
        raise ModelFileError('model data is empty')
    return data


def _check_expanded(infos) -> None:
    expanded = sum(info.file_size for info in infos)
    if expanded > MAX_EXPANDED_BYTES:
        raise ModelFileError(f'model data would expand to {expanded} bytes, more than the '
                             f'{MAX_EXPANDED_BYTES} a model file may hold: refused')


def encode(arrays: dict, metadata: dict) -> bytes:
    """Serialise arrays and metadata to the bytes of a model file."""
    payload = {name: np.ascontiguousarray(arrays[name], dtype=float)
               for name in list(ARRAYS) + list(OPTIONAL_ARRAYS) if name in arrays}
    meta = dict(metadata, magic=MAGIC)
    buffer = io.BytesIO()
    np.savez(buffer, format_version=np.int64(FORMAT_VERSION),
             metadata=np.array(json.dumps(meta, sort_keys=True)), **payload)
    return buffer.getvalue()


def decode(data: bytes) -> tuple:
    """Parse model-file bytes into ``(arrays, metadata)``; raise ModelFileError if unusable."""
    data = _as_bytes(data)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as members:
            infos = members.infolist()
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as error:
        raise ModelFileError(f'corrupt or truncated model data: {error}') from None
    _check_expanded(infos)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            names = set(archive.files)
            if 'format_version' not in names or 'metadata' not in names:
                raise ModelFileError('not a cvf_ros model file (no format_version/metadata)')
            stored = archive['format_version']
            if stored.shape != () or stored.dtype.kind not in 'iu':
                raise ModelFileError(f'model format_version is {stored!r}, not an integer')
            version = int(stored)
            if version != FORMAT_VERSION:
                raise ModelFileError(f'model file format version {version} is not supported '
                                     f'(this cvf_ros reads version {FORMAT_VERSION})')
            metadata = json.loads(str(archive['metadata']))
            missing = [name for name in ARRAYS if name not in names]
            if missing:
                raise ModelFileError(f'model file lacks arrays {missing}')
            arrays = {name: np.array(archive[name])
                      for name in list(ARRAYS) + list(OPTIONAL_ARRAYS) if name in names}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError, TypeError,
            json.JSONDecodeError, SyntaxError, tokenize.TokenError) as error:
        # (numpy parses the .npy header with Python's tokenizer: a flipped bit there raises
        # TokenError or SyntaxError.)
        raise ModelFileError(f'corrupt or truncated model data: {error}') from None
    if not isinstance(metadata, dict) or metadata.get('magic') != MAGIC:
        raise ModelFileError('not a cvf_ros model file (bad metadata)')
    for name, ndim in {**ARRAYS, **OPTIONAL_ARRAYS}.items():
        if name not in arrays:
            continue
        value = arrays[name]
        if value.ndim != ndim or value.dtype.kind != 'f':
            raise ModelFileError(f'model array {name!r} has shape {value.shape} and dtype '
                                 f'{value.dtype}, expected {ndim} dimensions of floats')
        if not np.all(np.isfinite(value)):
            raise ModelFileError(f'model array {name!r} holds non-finite values')
    return arrays, metadata


def write_atomically(path: str, data: bytes, before_replace=None) -> None:
    """
    Write ``data`` to ``path`` so readers see the old file or the new one, never a part.

    ``before_replace``, if given, is called with no arguments once the new bytes are synced in
    the temporary file and before it replaces ``path`` (a seam for tests of interrupted writes).
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix='.' + os.path.basename(path) + '.', dir=directory)
    try:
        with os.fdopen(fd, 'wb') as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        if before_replace is not None:
            before_replace()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def read(path: str) -> bytes:
    """Bytes of the model file at ``path``, with a clear error if it is missing."""
    try:
        with open(path, 'rb') as handle:
            return handle.read()
    except FileNotFoundError:
        raise ModelFileError(f'no model file at {path}') from None
    except OSError as error:
        raise ModelFileError(f'cannot read model file {path}: {error}') from None
