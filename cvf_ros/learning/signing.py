"""
Signed models: Ed25519 signatures over model files, and the counter that orders them.

A model's signer (the trainer, or ``cvf train --key``) holds an Ed25519 private key; every
policy holds the matching public key (or the private key: its public half is used). A signed
model file carries two more members (see ``model_file``): ``model_counter``, a number that grows
with every model the signer makes, and ``signature``, over the SHA-256 of every other member.
A policy with a key admits a model only if the signature verifies with its key and the counter
is newer than that of the model it runs, so neither a forged model nor a replayed old one
(validly signed, but superseded) can take over.

Why Ed25519 and not HMAC-SHA256: with a shared HMAC secret every policy host could sign models
for all the others; with Ed25519 a policy's key file can only verify. Verifying costs far less
than admitting the model (docs/security.md).

Key files are PEM, as ``openssl genpkey -algorithm ed25519`` writes them (private) and
``openssl pkey -pubout`` (public). A private key file must be readable by its owner only; a
public key file must not be writable by anyone else (whoever can replace it chooses which
models are trusted).
"""

from dataclasses import dataclass
import hashlib
import os
import re
import stat
import time
from typing import Optional

from cvf_ros.learning import model_file
from cvf_ros.learning.model_file import ModelFileError
import numpy as np

ALGORITHM = 'ed25519'
# The signature member holds 'ed25519:<key id>:<signature>', hex; refused above this length
# before it is parsed.
MAX_SIGNATURE_MEMBER = 1024
_SIGNATURE = re.compile(r'^ed25519:([0-9a-f]{16}):([0-9a-f]{128})$')


class KeyFileError(ValueError):
    """A key file that cannot be used: missing, unreadable, too open, or not an Ed25519 key."""


class SignatureError(ModelFileError):
    """A model whose signature is missing or does not verify with the configured key."""


def _key_id(public_raw: bytes) -> str:
    return hashlib.sha256(b'cvf_ros key id\0' + public_raw).hexdigest()[:16]


class ModelKey:
    """
    An Ed25519 key loaded from a PEM file: verifies, and signs when it is the private key.

    :param path: the key file.
    :raises KeyFileError: the reason the file cannot be used.
    """

    def __init__(self, path: str):
        from cryptography.exceptions import UnsupportedAlgorithm
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
        self.path = os.fspath(path)
        try:
            info = os.stat(self.path)
            with open(self.path, 'rb') as handle:
                pem = handle.read(64 * 1024)
        except OSError as error:
            raise KeyFileError(f'cannot read key file {self.path}: {error.strerror}') from None
        if not stat.S_ISREG(info.st_mode):
            raise KeyFileError(f'key file {self.path} is not a regular file')
        self._private = None
        try:
            if b'PRIVATE KEY' in pem:
                if info.st_mode & 0o077:
                    raise KeyFileError(
                        f'private key file {self.path} is accessible by group or others (mode '
                        f'{stat.S_IMODE(info.st_mode):04o}); it must be readable by its owner '
                        f'only: chmod 600 {self.path}')
                self._private = serialization.load_pem_private_key(pem, password=None)
                if not isinstance(self._private, ed25519.Ed25519PrivateKey):
                    raise KeyFileError(f'{self.path} is not an Ed25519 key (make one with '
                                       'openssl genpkey -algorithm ed25519)')
                self._public = self._private.public_key()
            else:
                if info.st_mode & 0o022:
                    raise KeyFileError(
                        f'public key file {self.path} is writable by group or others (mode '
                        f'{stat.S_IMODE(info.st_mode):04o}): whoever can replace it decides '
                        f'which models are trusted; chmod 644 {self.path}')
                self._public = serialization.load_pem_public_key(pem)
                if not isinstance(self._public, ed25519.Ed25519PublicKey):
                    raise KeyFileError(f'{self.path} is not an Ed25519 public key')
        except KeyFileError:
            raise
        except (ValueError, TypeError, UnsupportedAlgorithm) as error:
            raise KeyFileError(f'key file {self.path} is not a PEM Ed25519 key: '
                               f'{error}') from None
        raw = self._public.public_bytes(serialization.Encoding.Raw,
                                        serialization.PublicFormat.Raw)
        self.key_id = _key_id(raw)

    @property
    def can_sign(self) -> bool:
        """Whether this is the private key (the public key only verifies)."""
        return self._private is not None

    def sign(self, message: bytes) -> str:
        """Return the signature member's text for ``message``; KeyFileError for a public key."""
        if self._private is None:
            raise KeyFileError(f'{self.path} is a public key: it cannot sign models')
        return f'{ALGORITHM}:{self.key_id}:{self._private.sign(message).hex()}'

    def verify(self, message: bytes, signature: str) -> None:
        """Raise SignatureError unless ``signature`` (the member's text) signs ``message``."""
        from cryptography.exceptions import InvalidSignature
        match = _SIGNATURE.match(signature)
        if match is None:
            raise SignatureError('the model signature is malformed')
        if match.group(1) != self.key_id:
            raise SignatureError(f'the model is signed with key {match.group(1)}, not with the '
                                 f'configured key {self.key_id}')
        try:
            self._public.verify(bytes.fromhex(match.group(2)), message)
        except InvalidSignature:
            raise SignatureError('the model signature does not match its content (modified '
                                 'or forged)') from None


@dataclass(frozen=True)
class SignedModel:
    """
    What a verified signature says about a model.

    :param counter: the signer's model counter (larger is newer).
    :param digest: SHA-256 of the signed content, hex: equal digests are the same model.
    """

    counter: int
    digest: str


def sign_model(data: bytes, key: ModelKey, counter: int) -> bytes:
    """
    Return model-file bytes ``data`` with ``counter`` and a signature (an old one is replaced).

    :raises KeyFileError: ``key`` cannot sign.
    :raises ModelFileError: ``data`` is not a zip of members.
    """
    members = model_file.read_members(data)
    members.pop(model_file.SIGNATURE_MEMBER, None)
    members[model_file.COUNTER_MEMBER] = model_file.npy_bytes(np.int64(counter))
    signature = key.sign(model_file.signed_content(members))
    return model_file.with_members(
        members, {model_file.SIGNATURE_MEMBER: model_file.npy_bytes(np.array(signature))})


def verify_model(data: bytes, key: ModelKey) -> SignedModel:
    """
    Check the signature of model-file bytes against ``key``, before any array is parsed.

    :raises SignatureError: unsigned, signed with another key, or modified since signed.
    :raises ModelFileError: not a model file at all.
    """
    members = model_file.read_members(data)
    member = members.get(model_file.SIGNATURE_MEMBER)
    if member is None:
        raise SignatureError('the model is not signed')
    if len(member) > MAX_SIGNATURE_MEMBER:
        raise SignatureError(f'the model signature is malformed ({len(member)} bytes)')
    try:
        signature = str(model_file.read_npy(member))
    except ModelFileError:
        raise SignatureError('the model signature is malformed') from None
    content = model_file.signed_content(members)
    key.verify(content, signature)
    # Authenticated from here on: the counter was signed.
    counter_member = members.get(model_file.COUNTER_MEMBER)
    if counter_member is None:
        raise SignatureError('the signed model has no model counter')
    counter = model_file.read_npy(counter_member)
    if counter.shape != () or counter.dtype.kind not in 'iu':
        raise SignatureError('the signed model counter is not an integer')
    return SignedModel(int(counter), hashlib.sha256(content).hexdigest())


def load_key(path: str) -> Optional[ModelKey]:
    """Return the key at ``path``, or None for '' (no key: models are not signed or checked)."""
    return ModelKey(path) if path else None


class ModelCounter:
    """
    The signer's model counter: every :meth:`advance` is larger than any value given before.

    The next value is the larger of (the last one + 1) and the wall clock in microseconds, and
    it is written to ``path`` (atomically) before it is returned. The file keeps the counter
    growing across restarts whatever the clock does; the clock keeps it growing when there is
    no file (``path`` ''), or the file was lost, as long as the clock does not go back.

    :param path: where the last value is kept; '' keeps it in memory only.
    """

    def __init__(self, path: str = ''):
        self.path = path
        self.last = 0
        if path and os.path.exists(path):
            try:
                with open(path) as handle:
                    self.last = int(handle.read().strip() or 0)
            except (OSError, ValueError):
                self.last = 0   # unreadable: the clock still orders the next value

    def observe(self, counter: int) -> None:
        """Make sure the next value exceeds ``counter`` (e.g. that of a model already saved)."""
        self.last = max(self.last, int(counter))

    def advance(self) -> int:
        """Return a new, larger counter value, persisted first; OSError if it cannot be."""
        value = max(self.last + 1, time.time_ns() // 1000)
        if self.path:
            model_file.write_atomically(self.path, f'{value}\n'.encode())
        self.last = value
        return value


def counter_path(model_path: str) -> str:
    """Where a trainer writing ``model_path`` keeps its model counter ('' for no file)."""
    return model_path + '.counter' if model_path else ''


def write_signed(path: str, data: bytes, key: ModelKey) -> int:
    """Sign model bytes with the next counter kept beside ``path``, write them; return it."""
    counter = ModelCounter(counter_path(path)).advance()
    model_file.write_atomically(path, sign_model(data, key, counter))
    return counter


def read_verified(path: str, key: Optional[ModelKey]) -> bytes:
    """Return the model file at ``path``'s bytes; SignatureError unless signed with ``key``."""
    data = model_file.read(path)
    if key is not None:
        verify_model(data, key)
    return data


def _timing(function, repeats: int) -> dict:
    """Return the median and best of ``repeats`` calls of ``function``, ms."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append((time.perf_counter() - started) * 1e3)
    return {'median_ms': float(np.median(times)), 'best_ms': float(np.min(times))}


def benchmark(repeats: int = 50) -> list:
    """
    Time the verification of signed models of three sizes, beside HMAC-SHA256.

    The sizes: a 2-D field as the trainer makes it (curl_free, D = 100, certified region), a
    model of n = 32, D = 300 with 2000 region balls, and one of the policy's default
    ``max_model_bytes`` (the largest it admits). Each row also gives decoding the model
    (``from_bytes``, for the real field only) as the cost a signature adds to.
    """
    import hmac
    import tempfile
    from cvf_ros.learning.demonstrations import Demonstration
    from cvf_ros.learning.field import ContractingVectorField
    from cryptography.hazmat.primitives.asymmetric import ed25519
    from cryptography.hazmat.primitives import serialization
    rng = np.random.default_rng(0)
    times = np.linspace(0.0, 3.0, 200)
    demos = [Demonstration(0.1 * np.array([np.cos(a), np.sin(a)]) * np.exp(-1.6 * times)[:, None],
                           times) for a in (2.6, 2.95, 3.3)]
    field = ContractingVectorField(kernel='curl_free', n_features=100, bandwidth=0.5,
                                   regularization=1e-3, n_contraction_points=100,
                                   seed=0).fit(demos)

    def synthetic(n, D, balls):
        arrays = {'omega': rng.normal(size=(D, n)), 'phase': rng.random(D),
                  'theta': rng.normal(size=D * n), 'goal': np.zeros(n),
                  'equilibria': np.zeros((1, n)), 'region_centres': rng.normal(size=(balls, n)),
                  'region_radii': rng.random(balls), 'region_equilibrium': np.zeros(balls),
                  'region_scalars': np.ones(2)}
        return model_file.encode(arrays, {'n_dims': n})

    largest = synthetic(32, 300, 2000)
    limit = model_file.largest_model_bytes(32, 300)     # the policy's default max_model_bytes
    balls = int((limit - len(largest)) / (8 * 34)) + 2000
    models = [('2-D field, D = 100 (the tests)', field.to_bytes()),
              ('n = 32, D = 300, 2000 balls', largest),
              ('max_model_bytes default', synthetic(32, 300, balls))]
    with tempfile.TemporaryDirectory() as directory:
        path = os.path.join(directory, 'bench.key')
        pem = ed25519.Ed25519PrivateKey.generate().private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption())
        with open(os.open(path, os.O_WRONLY | os.O_CREAT, 0o600), 'wb') as handle:
            handle.write(pem)
        key = ModelKey(path)
    secret = rng.bytes(32)
    rows = []
    for name, data in models:
        signed = sign_model(data, key, 1)
        row = {'model': name, 'bytes': len(signed),
               'ed25519_verify': _timing(lambda: verify_model(signed, key), repeats),
               'hmac_sha256': _timing(lambda: hmac.new(secret, signed, 'sha256').digest(),
                                      repeats)}
        if name.startswith('2-D'):
            row['decode'] = _timing(lambda: ContractingVectorField.from_bytes(signed), repeats)
        rows.append(row)
    return rows


if __name__ == '__main__':
    import json
    results = benchmark()
    print(f'{"model":<34} {"bytes":>9} {"Ed25519 verify ms":>18} {"HMAC-SHA256 ms":>15} '
          f'{"decode ms":>10}')
    for result in results:
        decode = result.get('decode', {}).get('median_ms')
        print(f'{result["model"]:<34} {result["bytes"]:9d} '
              f'{result["ed25519_verify"]["median_ms"]:18.3f} '
              f'{result["hmac_sha256"]["median_ms"]:15.3f} '
              f'{"" if decode is None else f"{decode:.3f}":>10}')
    print(json.dumps(results))
