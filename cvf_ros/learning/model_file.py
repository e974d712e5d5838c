"""
The model file: a pickle-free ``.npz`` of arrays plus JSON metadata, with a format version.

``numpy.load(path, allow_pickle=False)`` reads it, so a file from another machine cannot run
code when loaded. Layout (format version 1):

- ``format_version``: int64 scalar;
- ``metadata``: a 0-d unicode array holding a JSON object (training settings, the fit report,
  the normalisation and free-form annotations such as ``dims`` and ``frame_id``);
- one array per learned quantity, listed with its expected dimensions in ``ARRAYS``, and the
  certified convergence region in ``OPTIONAL_ARRAYS``.
"""

import io
import json
import os
import tempfile
import tokenize
import zipfile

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
}


class ModelFileError(ValueError):
    """A model file or blob that cannot be used: corrupt, truncated, or of another version."""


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
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ModelFileError(f'model data must be bytes, got {type(data).__name__}')
    data = bytes(data)
    if not data:
        raise ModelFileError('model data is empty')
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as members:
            expanded = sum(info.file_size for info in members.infolist())
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as error:
        raise ModelFileError(f'corrupt or truncated model data: {error}') from None
    if expanded > MAX_EXPANDED_BYTES:
        raise ModelFileError(f'model data would expand to {expanded} bytes, more than the '
                             f'{MAX_EXPANDED_BYTES} a model file may hold: refused')
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            names = set(archive.files)
            if 'format_version' not in names or 'metadata' not in names:
                raise ModelFileError('not a cvf_ros model file (no format_version/metadata)')
            version = int(archive['format_version'])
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
