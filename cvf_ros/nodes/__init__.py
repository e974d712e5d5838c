"""ROS 2 nodes (trainer, policy, simulator): thin rclpy adapters around the learning core."""
