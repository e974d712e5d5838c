"""ament_python package for cvf_ros: Contracting Vector Fields as a ROS 2 motion generator."""

from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'cvf_ros'


def requirements(name: str) -> list:
    """Return the pinned requirements of ``name`` beside this file (comments dropped)."""
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), name)) as f:
        return [line.split('#')[0].strip() for line in f
                if line.split('#')[0].strip() and not line.startswith('-r')]


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    # Python dependencies come from requirements.txt (pip) or package.xml (rosdep): listing
    # them here would make setuptools' generated scripts refuse to start under colcon.
    install_requires=['setuptools'],
    # `pip install .[benchmarks]`: the peers `cvf benchmark` compares against, never needed
    # by the nodes, `cvf train` or `cvf plot` (test_layering.py runs those without them).
    extras_require={'benchmarks': requirements('requirements-benchmarks.txt')},
    zip_safe=True,
    maintainer='cvf_ros developers',
    maintainer_email='cvf_ros@example.com',
    description='Learning Contracting Vector Fields for stable imitation learning, on ROS 2.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'trainer_node = cvf_ros.nodes.trainer_node:main',
            'policy_node = cvf_ros.nodes.policy_node:main',
            'sim_node = cvf_ros.nodes.sim_node:main',
            'cvf = cvf_ros.cli:main',
        ],
    },
)
