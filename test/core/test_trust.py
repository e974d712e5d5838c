"""Signed models without DDS: keys, signatures, the model counter, admission and retrain."""

import io
import os
import subprocess

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.control.admission import ModelSlot, UntrustedModel
from cvf_ros.control.demonstration_buffer import DemonstrationBuffer
from cvf_ros.control.training import ModelTrainer
from cvf_ros.learning import model_file
from cvf_ros.learning.signing import (counter_path, KeyFileError, ModelCounter, ModelKey,
                                      sign_model, SignatureError, verify_model)
import numpy as np
import pytest

QUICK = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 60,
         'n_contraction_points': 60}


def make_key(directory, name='model', mode=0o600):
    """Write an Ed25519 key pair with openssl, as docs/security.md says; return the paths."""
    private = os.path.join(str(directory), f'{name}.key')
    public = os.path.join(str(directory), f'{name}.pub')
    subprocess.run(['openssl', 'genpkey', '-algorithm', 'ed25519', '-out', private],
                   check=True, capture_output=True)
    subprocess.run(['openssl', 'pkey', '-in', private, '-pubout', '-out', public],
                   check=True, capture_output=True)
    os.chmod(private, mode)
    os.chmod(public, 0o644)
    return private, public


@pytest.fixture(scope='module')
def keys(tmp_path_factory):
    directory = tmp_path_factory.mktemp('keys')
    return make_key(directory, 'trainer') + make_key(directory, 'other')


@pytest.fixture(scope='module')
def fields():
    first = ContractingVectorField(**QUICK).fit(curved_demos())
    second = ContractingVectorField(**QUICK).fit(curved_demos(goal=[0.3, -0.2]))
    for field in (first, second):
        field.annotations.update(dims=['x', 'y'], frame_id='world')
    return first, second


def test_key_files_open_to_others_are_refused_with_the_fix(tmp_path):
    private, public = make_key(tmp_path, mode=0o640)
    with pytest.raises(KeyFileError, match=r'accessible by group or others \(mode 0640\).*'
                                           'chmod 600'):
        ModelKey(private)
    os.chmod(public, 0o666)
    with pytest.raises(KeyFileError, match='writable by group or others'):
        ModelKey(public)
    with pytest.raises(KeyFileError, match='cannot read key file'):
        ModelKey(str(tmp_path / 'missing.key'))
    garbage = tmp_path / 'garbage.key'
    garbage.write_bytes(b'-----BEGIN PRIVATE KEY-----\nnot base64\n-----END PRIVATE KEY-----\n')
    os.chmod(garbage, 0o600)
    with pytest.raises(KeyFileError, match='not a PEM Ed25519 key'):
        ModelKey(str(garbage))
    rsa = tmp_path / 'rsa.key'
    subprocess.run(['openssl', 'genpkey', '-algorithm', 'rsa', '-pkeyopt', 'rsa_keygen_bits:1024',
                    '-out', str(rsa)], check=True, capture_output=True)
    os.chmod(rsa, 0o600)
    with pytest.raises(KeyFileError, match='not an Ed25519 key'):
        ModelKey(str(rsa))


def test_a_signed_model_verifies_and_loads_like_an_unsigned_one(keys, fields):
    private, public = ModelKey(keys[0]), ModelKey(keys[1])
    assert private.can_sign and not public.can_sign and private.key_id == public.key_id
    data = fields[0].to_bytes()
    signed = sign_model(data, private, 7)
    assert verify_model(signed, public).counter == 7
    # The file is still a model file for readers that ignore signatures (numpy.load included).
    np.testing.assert_array_equal(ContractingVectorField.from_bytes(signed).theta_,
                                  fields[0].theta_)
    with np.load(io.BytesIO(signed), allow_pickle=False) as archive:
        assert {'signature', 'model_counter', 'theta'} <= set(archive.files)
    # Re-signing replaces the counter and the signature.
    again = sign_model(signed, private, 8)
    assert verify_model(again, public).counter == 8
    with pytest.raises(KeyFileError, match='cannot sign'):
        sign_model(data, public, 9)


def test_unsigned_forged_and_foreign_models_are_refused(keys, fields):
    mine, other = ModelKey(keys[0]), ModelKey(keys[2])
    data = fields[0].to_bytes()
    with pytest.raises(SignatureError, match='not signed'):
        verify_model(data, mine)
    with pytest.raises(SignatureError, match='signed with key'):
        verify_model(sign_model(data, other, 1), mine)
    signed = sign_model(data, mine, 1)
    members = model_file.read_members(signed)
    # Any member changed after signing: another goal, another counter, an extra member.
    for name, value in ((model_file.COUNTER_MEMBER, model_file.npy_bytes(np.int64(99))),
                        ('goal.npy', model_file.npy_bytes(np.array([0.5, 0.5]))),
                        ('extra.npy', model_file.npy_bytes(np.zeros(3)))):
        forged = model_file.with_members({**members, name: value}, {})
        with pytest.raises(SignatureError, match='does not match'):
            verify_model(forged, mine)
    # The signature of one model on another model's content.
    transplanted = dict(model_file.read_members(sign_model(fields[1].to_bytes(), mine, 2)))
    transplanted[model_file.SIGNATURE_MEMBER] = members[model_file.SIGNATURE_MEMBER]
    with pytest.raises(SignatureError, match='does not match'):
        verify_model(model_file.with_members(transplanted, {}), mine)
    garbled = dict(members)
    garbled[model_file.SIGNATURE_MEMBER] = b'\x93NUMPY garbage'
    with pytest.raises(SignatureError, match='malformed'):
        verify_model(model_file.with_members(garbled, {}), mine)
    with pytest.raises(model_file.ModelFileError):
        verify_model(b'not a zip', mine)


def test_the_counter_only_grows_across_restarts_and_clock_jumps(tmp_path, monkeypatch):
    path = str(tmp_path / 'model.npz.counter')
    counter = ModelCounter(path)
    first, second = counter.advance(), counter.advance()
    assert second > first
    import cvf_ros.learning.signing as signing
    monkeypatch.setattr(signing.time, 'time_ns', lambda: 0)   # the clock went back to 1970
    restarted = ModelCounter(path)
    assert restarted.advance() == second + 1
    memory_only = ModelCounter('')
    memory_only.observe(10 ** 18)
    assert memory_only.advance() == 10 ** 18 + 1


def test_slot_with_a_key_refuses_forgeries_and_replays_and_keeps_the_model(keys, fields):
    key = ModelKey(keys[0])
    slot = ModelSlot(['x', 'y'], 'world', key=key)
    old = sign_model(fields[1].to_bytes(), key, 5)
    new = sign_model(fields[0].to_bytes(), key, 6)
    with pytest.raises(UntrustedModel, match='not signed'):
        slot.install_bytes(fields[0].to_bytes(), 'unsigned')
    assert slot.current is None
    assert slot.install_bytes(new, 'new') is not None
    in_use = slot.current
    with pytest.raises(UntrustedModel, match='not newer than 6.*replayed'):
        slot.install_bytes(old, 'replay')
    same_counter = sign_model(fields[1].to_bytes(), key, 6)
    with pytest.raises(UntrustedModel, match='content differs'):
        slot.install_bytes(same_counter, 'same counter')
    with pytest.raises(UntrustedModel, match='signed with key'):
        slot.install_bytes(sign_model(fields[1].to_bytes(), ModelKey(keys[2]), 99), 'foreign')
    assert slot.current is in_use
    assert slot.install_bytes(new, 'again') is None          # the model in use: no change
    assert slot.current is in_use
    newer = slot.install_bytes(sign_model(fields[1].to_bytes(), key, 7), 'newer')
    np.testing.assert_allclose(newer.goal, [0.3, -0.2], atol=0.05)


def test_reload_checks_the_signature_and_old_files_load_without_a_key(tmp_path, keys, fields):
    path = str(tmp_path / 'model.npz')
    fields[0].save(path)                                    # an unsigned file, as made before
    ok, message = ModelSlot(['x', 'y'], 'world').load(path)
    assert ok, message
    slot = ModelSlot(['x', 'y'], 'world', key=ModelKey(keys[1]))
    ok, message = slot.load(path)
    assert not ok and 'not signed' in message and 'keeping no model' in message
    model_file.write_atomically(path, sign_model(fields[0].to_bytes(), ModelKey(keys[0]), 3))
    ok, message = slot.load(path)
    assert ok and message.startswith('model loaded from'), message
    ok, message = slot.load(path)
    assert ok and 'is the one in use' in message


def curved_buffer() -> DemonstrationBuffer:
    """Return a buffer holding curved_demos() in frame 'world', on dims x, y."""
    buffer = DemonstrationBuffer(['x', 'y'])
    for k, demo in enumerate(curved_demos()):
        positions = np.column_stack([demo.positions, np.zeros(len(demo.times))])   # (T, 3)
        buffer.accept(positions, demo.times, 'world', f'demo[{k}]')
    return buffer


def test_retrain_signs_with_a_growing_counter_that_survives_a_restart(tmp_path, keys):
    key = ModelKey(keys[0])
    path = str(tmp_path / 'trained.npz')
    buffer = curved_buffer()
    trainer = ModelTrainer(buffer, path, key=key)
    first = trainer.retrain(QUICK)
    assert first.success and 'signed (model counter' in first.message, first.message
    with open(path, 'rb') as handle:
        assert handle.read() == first.data                  # the file carries the signature
    counter = verify_model(first.data, key).counter
    restarted = ModelTrainer(buffer, path, key=key)
    assert restarted.load_saved() == first.data             # re-published as signed
    second = restarted.retrain(QUICK)
    assert verify_model(second.data, key).counter > counter
    # Without a key the same trainer neither signs nor checks.
    plain = ModelTrainer(buffer, str(tmp_path / 'plain.npz')).retrain(QUICK)
    with pytest.raises(SignatureError, match='not signed'):
        verify_model(plain.data, key)
    assert ModelTrainer(buffer, path).load_saved() is not None
    # A saved file that is not signed by the key is not re-published.
    with pytest.raises(SignatureError):
        ModelTrainer(buffer, str(tmp_path / 'plain.npz'), key=key).load_saved()


def test_a_fit_the_gate_refuses_is_neither_signed_nor_published_and_takes_no_counter(
        tmp_path, keys):
    key = ModelKey(keys[0])
    path = str(tmp_path / 'trained.npz')
    buffer = curved_buffer()
    gated = dict(QUICK, speed_profile=True)    # as in test_user_paths: the gate can tell them
    trainer = ModelTrainer(buffer, path, key=key)
    first = trainer.retrain(gated)
    assert first.success and 'gate: passed' in first.message, first.message
    with open(counter_path(path)) as handle:
        counter = handle.read()
    refused = trainer.retrain(dict(gated, bandwidth=3.0))    # a 10 times too wide kernel
    assert not refused.success and refused.data is None, refused.message
    assert refused.message.startswith('not published: gate: refused')
    assert 'model counter' not in refused.message
    with open(counter_path(path)) as handle:
        assert handle.read() == counter                      # not advanced
    with open(path, 'rb') as handle:
        assert handle.read() == first.data
    assert trainer.counter.last == verify_model(first.data, key).counter
    after = trainer.retrain(gated)
    assert verify_model(after.data, key).counter > verify_model(first.data, key).counter


def test_cvf_train_signs_and_cvf_plot_checks_with_key(tmp_path, keys, capsys):
    from cvf_ros.cli import main
    out = str(tmp_path / 'angle.npz')
    common = ['--lasa', 'Angle', '--demos', '0,1', '--n-features', '40',
              '--n-contraction-points', '40']
    assert main(['train'] + common + ['--out', out, '--key', keys[0]]) == 0
    with open(out, 'rb') as handle:
        first = verify_model(handle.read(), ModelKey(keys[1])).counter
    assert main(['train'] + common + ['--out', out, '--key', keys[0]]) == 0
    with open(out, 'rb') as handle:
        assert verify_model(handle.read(), ModelKey(keys[1])).counter > first
    figure = str(tmp_path / 'angle.png')
    assert main(['plot', out, '--lasa', 'Angle', '--out', figure, '--key', keys[1]]) == 0
    assert os.path.getsize(figure) > 0
    capsys.readouterr()
    assert main(['plot', out, '--lasa', 'Angle', '--out', figure, '--key', keys[3]]) == 2
    assert 'signed with key' in capsys.readouterr().err
