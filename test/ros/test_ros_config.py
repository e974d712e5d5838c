"""config/*.yaml: one commented params file per node, matching the declared parameters."""

import os

from cvf_ros.nodes import policy_node, sim_node, trainer_node
from geometry_msgs.msg import PoseStamped, TwistStamped
import pytest
from ros_harness import REPO
from std_srvs.srv import Trigger
import yaml

NODES = [('trainer_node.yaml', 'cvf_trainer', trainer_node.PARAMETERS),
         ('policy_node.yaml', 'cvf_policy', policy_node.PARAMETERS),
         ('sim_node.yaml', 'cvf_sim', sim_node.PARAMETERS)]


def config_path(name):
    return os.path.join(REPO, 'config', name)


@pytest.mark.parametrize('file_name, node_name, specs', NODES)
def test_params_file_lists_every_parameter_with_its_default(file_name, node_name, specs):
    with open(config_path(file_name)) as handle:
        text = handle.read()
    content = yaml.safe_load(text)
    assert list(content) == [node_name]
    values = content[node_name]['ros__parameters']
    assert list(values) == [spec.name for spec in specs], 'same parameters, same order'
    for spec in specs:
        value = values[spec.name]
        assert value == spec.default, f'{spec.name}: {value!r} != default {spec.default!r}'
        assert type(value) is type(spec.default), f'{spec.name}: YAML type {type(value)}'
        if isinstance(value, list):
            assert all(type(v) is spec.item_type for v in value), spec.name
    # Every parameter line is preceded by a comment explaining it.
    lines = text.splitlines()
    for spec in specs:
        index = next(i for i, line in enumerate(lines)
                     if line.strip().startswith(spec.name + ':'))
        assert lines[index - 1].strip().startswith('#'), f'{spec.name} has no comment'


@pytest.mark.ros
def test_nodes_start_from_their_params_files(bed):
    poses = bed.collect(PoseStamped, 'pose')
    commands = bed.collect(TwistStamped, 'cmd_vel')
    for file_name, _, _ in NODES:
        bed.start(file_name[:-len('.yaml')], ros_args=['--params-file', config_path(file_name)])
    bed.wait_for(lambda: len(poses) > 10, 30.0, 'poses from cvf_sim')
    bed.wait_for(lambda: len(commands) > 100, 30.0, 'cmd_vel from cvf_policy')
    assert poses[-1][1].header.frame_id == 'world'
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert not answer.success and 'no demonstrations held' in answer.message


def test_parameters_page_is_generated_from_the_declarations():
    from cvf_ros.nodes.params import parameters_page
    with open(os.path.join(REPO, 'docs', 'parameters.md')) as handle:
        assert handle.read() == parameters_page(), (
            'docs/parameters.md is stale: python -m cvf_ros.nodes.params > docs/parameters.md')


@pytest.mark.parametrize('file_name, node_name, specs', NODES)
def test_readme_names_every_parameter(file_name, node_name, specs):
    with open(os.path.join(REPO, 'README.md')) as handle:
        readme = handle.read()
    missing = [spec.name for spec in specs if f'`{spec.name}`' not in readme]
    assert not missing, f'README.md does not name {node_name} parameters {missing}'
