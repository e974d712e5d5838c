"""
cvf_ros: learn contracting vector fields from demonstrations and serve them on ROS 2.

The learning core (``cvf_ros.learning``, ``cvf_ros.data``, ``cvf_ros.evaluation``) imports neither
rclpy nor message types; the nodes in ``cvf_ros.nodes`` are thin adapters around it.
"""

__all__ = ['ContractingVectorField', 'Demonstration']


def __getattr__(name):
    # Imported on first use, so that ``cvf`` can start its worker processes before it imports
    # numpy, scipy and the solvers (cvf_ros.learning.workers).
    if name == 'ContractingVectorField':
        from cvf_ros.learning.field import ContractingVectorField
        return ContractingVectorField
    if name == 'Demonstration':
        from cvf_ros.learning.demonstrations import Demonstration
        return Demonstration
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
