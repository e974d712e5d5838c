# Parameters of cvf_sim (cvf_ros sim_node), a kinematic end effector, with their defaults.
#   ros2 run cvf_ros sim_node --ros-args --params-file <share>/cvf_ros/config/sim_node.yaml
# All can be changed at run time; initial_position and initial_orientation apply at the next
# ~/reset.
cvf_sim:
  ros__parameters:
    # Start position [x, y, z], m, in frame_id; a shorter list leaves the other axes at 0.
    # Write floats (0.0, not 0): the parameter is double[].
    initial_position: [0.0, 0.0, 0.0]
    # Start orientation, unit quaternion [x, y, z, w] in frame_id (floats).
    initial_orientation: [0.0, 0.0, 0.0, 1.0]
    # Integration and pose publishing rate, Hz (> 0, <= 2000).
    rate_hz: 100.0
    # Frame of the published pose; cmd_vel in another (non-empty) frame is rejected.
    frame_id: 'world'
    # A velocity command older than this counts as zero, s (>= 0); 0 = keep the last command.
    cmd_timeout: 0.5
