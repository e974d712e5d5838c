"""
The control layer: what the policy computes each tick and what the trainer keeps, without ROS.

Nothing here imports rclpy or message types, so the nodes (``cvf_ros.nodes``) are wiring
around these objects and the evaluation drives the same closed loop the robot runs.

- :mod:`~cvf_ros.control.limiter`: the speed clamp and the per-tick acceleration ramp.
- :mod:`~cvf_ros.control.closed_loop`: the hybrid closed loop (clock, mode, velocity, rollout).
- :mod:`~cvf_ros.control.admission`: building and checking a model before it may command.
- :mod:`~cvf_ros.control.policy`: one command tick (model, pose age, goal, loop, limiter).
- :mod:`~cvf_ros.control.demonstration_buffer`: demonstrations accepted, rejected, persisted.
- :mod:`~cvf_ros.control.training`: a retrain on a snapshot of the buffer, saved atomically.
"""
