# Parameters of cvf_policy (cvf_ros policy_node), with their defaults.
#   ros2 run cvf_ros policy_node --ros-args --params-file <share>/cvf_ros/config/policy_node.yaml
# Every parameter not marked read-only can be changed at run time.
cvf_policy:
  ros__parameters:
    # Model file loaded at start-up and by ~/reload; '' = wait for a model on the model topic.
    model_path: ''
    # cmd_vel publishing rate, Hz (10-2000: robots time out velocity commands that come slower).
    rate_hz: 500.0
    # Axes of the pose the field lives on, out of 'x', 'y', 'z' (quote them: plain YAML reads
    # y as a boolean), then optionally 'rx', 'ry', 'rz' (the orientation, as the rotation
    # vector from the goal orientation). Must match the dims the model was trained on.
    # Read-only.
    dims: ['x', 'y', 'z']
    # Cap on the speed of cmd_vel, m/s (> 0); a faster field velocity is scaled down, keeping
    # its direction. The limit in use is min(this, speed_margin x the model's demonstrated peak
    # speed); at each model load the node warns if this is below that peak. With orientation
    # in dims, a cap below the peak serves the whole pose command slower instead, so that the
    # linear and angular parts keep in step.
    max_linear_speed: 1.0
    # The speed limit in units of the model's demonstrated peak speed (>= 0), capped by
    # max_linear_speed; 0.0 = max_linear_speed alone (also for models without a peak).
    speed_margin: 1.25
    # Limit on the change of cmd_vel, m/s^2 (> 0), applied per tick (max_linear_accel / rate_hz).
    # Below the model's demonstrated peak acceleration the field is served slower, at
    # sqrt(max_linear_accel / peak) of its speed: the robot keeps the demonstrated path and
    # takes longer (the node warns at model load and says the factor on /diagnostics).
    max_linear_accel: 1.0
    # With orientation in dims: cap on the angular speed of cmd_vel, rad/s (axis kept); the
    # limit in use is min(this, speed_margin x the model's demonstrated peak angular speed);
    # below that peak the whole pose command is served slower, as for max_linear_speed.
    max_angular_speed: 2.0
    # Limit on the change of the angular command, rad/s^2 (applied per tick); below the
    # demonstrated peak the field is served slower, as for max_linear_accel (the slower of the
    # two applies).
    max_angular_accel: 4.0
    # A pose older than this is stale and cmd_vel ramps to zero, s (> 0).
    pose_timeout: 0.2
    # Within this distance of the attractor cmd_vel ramps to zero, m (>= 0).
    goal_tolerance: 0.001
    # With orientation in dims: cmd_vel ramps to zero only once also within this angle of the
    # goal orientation, rad (>= 0).
    goal_angle_tolerance: 0.005
    # true: command the closed loop that reaches the goal from any pose (the learned field for
    # the model's trust time from each start, then the Lyapunov-corrected field until the pose
    # is in the certified region, then the learned field); false: the learned field only.
    # Read-only.
    global_convergence: true
    # Frame pose and goal must be in, and the frame a model must have been trained in (if it
    # names one); '' = the frame the model was trained in (any frame for a model that names
    # none). There is no tf2: poses must come in that frame. Also the cmd_vel frame before the
    # first pose. Read-only.
    frame_id: ''
    # true: command from the start; false: zero twists until ~/enable true. Read-only.
    start_enabled: true
    # What a goal received on the goal topic does on a model swap (model topic or ~/reload):
    # 'keep' moves the new model to it, 'reset' drops it for the new model's own goal.
    goal_on_new_model: 'keep'
    # SCHED_FIFO priority (1 to 99) of the cmd_vel thread, as ros2_control's controller_manager
    # does; 0 = normal scheduling. Without the right (CAP_SYS_NICE or an rtprio limit) the node
    # warns and runs with normal scheduling. Read-only.
    thread_priority: 50
    # Rate of ~/predicted_path, Hz (0 to 10); 0 disables it.
    prediction_rate_hz: 10.0
    # Duration of the ~/predicted_path rollout, s (> 0).
    prediction_horizon: 10.0
    # Integration steps of the ~/predicted_path rollout (2 to 2000).
    prediction_steps: 100
    # Ed25519 key (PEM: the public key, or the private one) every model must be signed with,
    # with a model counter newer than that of the model in use; '' = models are not checked:
    # anyone who can publish on model commands the robot. Read-only. See docs/security.md.
    model_key_file: ''
    # Model messages larger than this (bytes, serialized) are refused before they are
    # decoded; the default fits the largest model the trainer is sized for (n = 32, D = 300).
    max_model_bytes: 6368956
