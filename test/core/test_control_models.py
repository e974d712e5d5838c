"""Model admission and the demonstration buffer and retrain of the control layer, no DDS."""

import io
import json
import os
import threading
import time

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.control.admission import (AdmissionError, admit, far_goal_note, field_from_bytes,
                                       ModelSlot)
from cvf_ros.control.closed_loop import Mode
from cvf_ros.control.demonstration_buffer import DemonstrationBuffer, MAX_REASONS_HELD
from cvf_ros.control.training import ModelTrainer
from cvf_ros.data.bags import DemonstrationStore
from cvf_ros.learning import model_file
from cvf_ros.learning.model_file import ModelFileError
import numpy as np
import pytest

QUICK = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 40,
         'n_contraction_points': 40}


@pytest.fixture(scope='module')
def field():
    field = ContractingVectorField(**QUICK).fit(curved_demos())
    field.annotations.update(dims=['x', 'y'], frame_id='world')
    return field


def xyz(demo):
    """Return a 2-D demonstration's positions (T, 3) on x, y, z (z = 0) and its times (T,)."""
    return np.column_stack([demo.positions, np.zeros(len(demo.times))]), demo.times


# -- admission ----------------------------------------------------------------------------------

def test_admission_refuses_other_dims_frames_and_sizes_with_the_reason(field):
    with pytest.raises(AdmissionError, match=r"trained on dims \['x', 'y'\].*\['x', 'z'\]"):
        admit(field, ['x', 'z'])
    with pytest.raises(AdmissionError, match="trained in frame 'world'.*'base'"):
        admit(field, ['x', 'y'], frame_id='base')
    bare = ContractingVectorField.from_bytes(field.to_bytes())
    bare.annotations.clear()
    with pytest.raises(AdmissionError, match=r"2 dimensions, dims is \['x', 'y', 'z'\]"):
        admit(bare, ['x', 'y', 'z'])
    model = admit(bare, ['x', 'y'], frame_id='base')    # a model naming no frame: any
    assert model.frame_id == '' and model.loop.global_field is not None
    assert admit(field, ['x', 'y'], closed_loop=False).loop.global_field is None


def test_admission_refuses_corrupt_and_other_format_versions(field):
    data = field.to_bytes()
    with pytest.raises(ModelFileError, match='corrupt or truncated'):
        field_from_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match='empty'):
        field_from_bytes(b'')
    arrays, metadata = model_file.decode(data)
    buffer = io.BytesIO()
    np.savez(buffer, format_version=np.int64(model_file.FORMAT_VERSION + 1),
             metadata=np.array(json.dumps(metadata)), **arrays)
    with pytest.raises(ModelFileError, match='format version'):
        field_from_bytes(buffer.getvalue())


def test_slot_keeps_the_current_model_when_one_is_refused(field, tmp_path):
    slot = ModelSlot(['x', 'y'], frame_id='world')
    ok, message = slot.load(str(tmp_path / 'none.npz'))
    assert not ok and message.startswith(f'cannot use model {tmp_path / "none.npz"}: no model')
    assert message.endswith('; keeping no model')
    path = tmp_path / 'model.npz'
    field.save(str(path))
    ok, message = slot.load(str(path))
    assert ok and message.startswith(f'model loaded from {path}: ')
    current = slot.current
    (tmp_path / 'bad.npz').write_bytes(b'not a model')
    ok, message = slot.load(str(tmp_path / 'bad.npz'))
    assert not ok and 'corrupt' in message and message.endswith('keeping the current model')
    with pytest.raises(ValueError, match='format version|corrupt'):
        slot.install_bytes(b'PK\x03\x04' + bytes(40), 'the topic')
    assert slot.current is current


def test_goal_moves_the_model_now_and_later_ones(field):
    slot = ModelSlot(['x', 'y'])
    goal = field.goal_ + np.array([0.2, -0.1])
    assert slot.move_goal(goal) is None              # stored until a model arrives
    model = slot.install(field, 'test')
    np.testing.assert_allclose(model.goal, goal)
    np.testing.assert_allclose(model.field(goal), 0.0, atol=1e-9)
    model.loop.mode(goal + 1.0, 0.0)
    moved = slot.move_goal(field.goal_)
    assert slot.current is moved and moved.loop.state is None   # a new goal is a new start
    np.testing.assert_allclose(moved.goal, field.goal_)
    assert moved.loop.mode(field.goal_ + 1.0, 0.0) is Mode.TRUSTED
    assert far_goal_note(moved) is None and far_goal_note(model) is None   # nearby goals


def test_a_goal_moved_far_from_the_motion_is_said(field):
    slot = ModelSlot(['x', 'y'])
    slot.install(field, 'test')
    scale = field.length_scale_
    near = slot.move_goal(field.goal_ + np.array([0.0, 2.9 * scale]))
    assert far_goal_note(near) is None
    far = slot.move_goal(field.goal_ + np.array([0.0, 3.1 * scale]))
    note = far_goal_note(far)
    assert note is not None and '3.1 times the size of the demonstrated motion' in note


# -- the demonstration buffer -------------------------------------------------------------------

def test_buffer_accepts_and_rejects_with_reasons():
    demo = curved_demos(n_demos=1)[0]
    positions, times = xyz(demo)
    warnings = []
    buffer = DemonstrationBuffer(['x', 'y'], warn=warnings.append)
    assert buffer.accept(positions, times, 'world', 'good') == (1, None)
    assert buffer.frame_id == 'world'                        # the first one sets the frame
    cases = {
        'nan': (np.where(np.arange(len(times))[:, None] == 3, np.nan, positions), times),
        'short': (positions[:2], times[:2]),
        'stamps': (positions, times[::-1]),
        'frame': (positions, times),
        'off axis': (positions + np.array([0.0, 0.0, 1.0]) * times[:, None], times),
    }
    reasons = {}
    for name, (p, t) in cases.items():
        count, reasons[name] = buffer.accept(p, t, 'base' if name == 'frame' else 'world', name)
        assert count is None and reasons[name].startswith(f'{name}: ')
    assert 'finite' in reasons['nan'] and "frame 'base'" in reasons['frame']
    assert len(warnings) == len(cases) and len(buffer) == 1
    snapshot = buffer.snapshot()
    assert [d.positions.shape for d in snapshot.demos] == [(len(times), 2)]
    np.testing.assert_array_equal(snapshot.demos[0].positions, demo.positions)
    assert snapshot.frame_id == 'world'
    assert snapshot.rejected == list(reasons.values()) and snapshot.n_rejected == len(cases)
    again = buffer.snapshot()
    assert again.rejected == [] and again.n_rejected == 0 and len(again.demos) == 1
    assert buffer.clear() == (True, 'forgot 1 demonstrations')
    assert len(buffer) == 0 and buffer.frame_id == ''


def test_buffer_holds_a_bounded_number_of_reasons():
    buffer = DemonstrationBuffer(['x', 'y'])
    for k in range(MAX_REASONS_HELD + 7):
        buffer.reject(f'path[{k}]', 'bad')
    snapshot = buffer.snapshot()
    assert len(snapshot.rejected) == MAX_REASONS_HELD
    assert snapshot.n_rejected == MAX_REASONS_HELD + 7


def test_persisted_demonstrations_come_back_after_a_restart(tmp_path):
    demos = curved_demos(n_demos=2)
    infos = []
    buffer = DemonstrationBuffer(['x', 'y'], store=DemonstrationStore(tmp_path / 'data'),
                                 info=infos.append)
    for k, demo in enumerate(demos):
        count, _ = buffer.accept(*xyz(demo), 'world', f'demo[{k}]')
        assert count == k + 1
    assert sorted(os.listdir(tmp_path / 'data')) == ['demo_000000', 'demo_000001']
    assert 'saved as demo_000000' in infos[0]
    # A new buffer on the same directory (a restarted trainer) holds them again.
    restarted = DemonstrationBuffer(['x', 'y'], store=DemonstrationStore(tmp_path / 'data'))
    assert restarted.load_store() == f'reloaded 2 demonstrations from {tmp_path / "data"}'
    snapshot = restarted.snapshot()
    assert snapshot.frame_id == 'world' and not snapshot.rejected
    for got, demo in zip(snapshot.demos, demos):
        np.testing.assert_allclose(got.positions, demo.positions, atol=1e-12)
        np.testing.assert_allclose(got.times, demo.times - demo.times[0], atol=1e-9)
    assert restarted.clear() == (True, 'forgot 2 demonstrations (deleted 2 from data_dir)')
    assert os.listdir(tmp_path / 'data') == []


def test_a_demonstration_that_cannot_be_saved_is_not_kept(tmp_path):
    (tmp_path / 'file').write_text('not a directory')
    buffer = DemonstrationBuffer(['x', 'y'], store=DemonstrationStore(tmp_path / 'file'))
    count, reason = buffer.accept(*xyz(curved_demos(n_demos=1)[0]), '', 'demo')
    assert count is None and 'cannot be saved in data_dir' in reason and len(buffer) == 0


def test_recording_keeps_increasing_stamps_and_ends_as_one_demonstration():
    buffer = DemonstrationBuffer(['x', 'y'])
    assert buffer.stop_recording() == (False, 'not recording')
    assert buffer.start_recording() == (True, "recording pose on ['x', 'y']")
    assert not buffer.start_recording()[0]
    assert buffer.stop_recording() == (False, 'recording[0] rejected: no valid pose arrived '
                                              'while recording')
    buffer.start_recording()
    recording = buffer.recording
    for k in range(10):
        assert recording.add(100.0 + 0.1 * k, np.array([1.0 - 0.1 * k, 0.05 * k, 0.0]),
                             'world') is None
    assert recording.add(100.0, np.zeros(3), 'world') == 'a pose whose stamp does not increase'
    assert buffer.recording_frame() == 'world'
    ok, message = buffer.stop_recording()
    assert ok and message == ('kept recording[0]: 10 poses over 0.9 s; 1 demonstrations held; '
                              'ignored 1 poses: 1 x a pose whose stamp does not increase')
    assert buffer.recording is None and buffer.frame_id == 'world'


# -- retrain ------------------------------------------------------------------------------------

def test_retrain_saves_atomically_answers_busy_and_keeps_the_old_model(tmp_path):
    path = tmp_path / 'model.npz'
    buffer = DemonstrationBuffer(['x', 'y'])
    trainer = ModelTrainer(buffer, str(path))
    answer = trainer.retrain(QUICK)
    assert not answer.success and answer.message == 'no demonstrations held; no model yet'
    for k, demo in enumerate(curved_demos()):
        buffer.accept(*xyz(demo), 'world', f'demo[{k}]')
    buffer.reject('demo[3]', 'bad')
    answer = trainer.retrain(QUICK)
    assert answer.success and answer.message.startswith('3 demos'), answer.message
    assert answer.message.endswith('; rejected 1: demo[3]: bad')
    assert path.read_bytes() == answer.data
    saved = ContractingVectorField.load(str(path))
    assert saved.annotations['dims'] == ['x', 'y'] and saved.annotations['frame_id'] == 'world'

    # The write waits between the synced temporary file and the rename (the seam a test uses
    # to kill the trainer mid-write): meanwhile a second retrain is busy and the old file stays.
    first = path.read_bytes()
    trainer.write_delay = 1.0
    slow = []
    thread = threading.Thread(target=lambda: slow.append(trainer.retrain(QUICK)))
    thread.start()
    deadline = time.monotonic() + 30.0
    while not [n for n in os.listdir(tmp_path) if n.startswith('.model.npz.')]:
        assert time.monotonic() < deadline, 'the model write did not begin'
        time.sleep(0.01)
    assert trainer.retrain(QUICK).message == 'busy: a retrain is already running'
    assert path.read_bytes() == first
    thread.join()
    assert slow[0].success and os.listdir(tmp_path) == ['model.npz']
    # A leftover of a killed write is removed, model_path never.
    (tmp_path / '.model.npz.abc123').write_bytes(b'partial')
    assert trainer.remove_stale_temporaries() == ['.model.npz.abc123']
    assert os.listdir(tmp_path) == ['model.npz']
    restarted = ModelTrainer(buffer, str(path))
    assert restarted.load_saved() == path.read_bytes() and restarted.field is not None


def test_a_failed_fit_answers_why_and_keeps_the_previous_model(tmp_path):
    buffer = DemonstrationBuffer(['x', 'y'])
    buffer.accept(*xyz(curved_demos(n_demos=1)[0]), '', 'demo')
    trainer = ModelTrainer(buffer)
    answer = trainer.retrain(dict(QUICK, n_features=-1))
    assert not answer.success and answer.data is None
    assert 'no model yet' in answer.message and trainer.field is None
