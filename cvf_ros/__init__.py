"""
cvf_ros: learn contracting vector fields from demonstrations and serve them on ROS 2.

The learning core (``cvf_ros.learning``, ``cvf_ros.data``, ``cvf_ros.evaluation``) imports neither
rclpy nor message types; the nodes in ``cvf_ros.nodes`` are thin adapters around it.
"""

from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.field import ContractingVectorField

__all__ = ['ContractingVectorField', 'Demonstration']
