# Parameters of cvf_trainer (cvf_ros trainer_node), with their defaults.
#   ros2 run cvf_ros trainer_node --ros-args --params-file <share>/cvf_ros/config/trainer_node.yaml
# "read-only" parameters are read at start-up; the others can be changed with `ros2 param set`
# and apply to the next ~/retrain.
cvf_trainer:
  ros__parameters:
    # rosbag2 bags (directories, or .mcap / .db3 files) whose demonstrations are loaded at
    # start-up. Read-only.
    bag_paths: []
    # Topic read from those bags: nav_msgs/msg/Path (one demonstration per message, timed by
    # poses[i].header.stamp) or geometry_msgs/msg/PoseStamped (a stream split into
    # demonstrations where its stamps jump forward or back). Read-only.
    bag_topic: '/demonstrations'
    # Axes of the poses the field is learned on, out of 'x', 'y', 'z', optionally followed by
    # 'rx', 'ry', 'rz' (all three: the orientation is learned too). Quote them: plain YAML
    # reads y as a boolean. Saved in the model; the policy's dims must match. Read-only.
    dims: ['x', 'y', 'z']
    # Frame the demonstrations must be in; '' = the first demonstration received sets it.
    # Saved in the model. Read-only.
    frame_id: ''
    # Model file written atomically after each successful ~/retrain (directories are created);
    # '' = the model is only published on the model topic. Read-only.
    model_path: ''
    # Directory where every demonstration received on the topic or recorded is kept, one
    # rosbag2 (mcap, nav_msgs/Path, x y z) per demonstration, and reloaded at start-up;
    # ~/clear_demonstrations deletes them; '' = not persisted. Read-only.
    data_dir: ''
    # Matrix-valued kernel: 'curl_free' (a gradient field), 'gaussian_separable', or 'auto'
    # (chosen by held-out validation).
    kernel: 'auto'
    # Number of random Fourier features (>= 1).
    n_features: 200
    # Kernel bandwidth, in units of the demonstrations' RMS distance to the goal (unitless);
    # 0.0 = chosen from the data.
    bandwidth: 0.0
    # Ridge weight, relative to the mean squared demonstrated velocity (unitless);
    # negative = chosen from the data, 0.0 = no regularisation.
    regularization: -1.0
    # Fit the demonstrations' phase-aligned average: 'auto' (when they repeat one motion: each
    # within 0.3, RMS, of the average), 'true', or 'false' (all their samples).
    average: 'auto'
    # Every second contraction point is moved up to this far from the fitted samples (units of
    # the demonstrations' RMS distance to the goal), so the field contracts on a tube around
    # them; 0.0 = at the samples.
    tube_radius: 0.05
    # Contraction rate, in units of 1 / (mean demonstration duration) (>= 0).
    tau: 0.1
    # Points where the contraction constraint is imposed; 0 = plain regression.
    n_contraction_points: 250
    # Weight of the slack of the contraction constraints; <= 0.0 makes them hard, and the solve
    # can then be infeasible (~/retrain answers with the solver's status, the model stays).
    slack_penalty: 10.0
    # Seed of the random features and of the contraction points; -1 = a new random seed for
    # each fit (kept in the model).
    seed: 0
    # Cone program solver: 'auto' (by the problem's size), 'scs', 'ipm' (the interior-point
    # method written for the program), 'clarabel' or 'cvxpy-scs'.
    solver: 'auto'
    # Retrain once at start-up, after loading the bags. Read-only.
    train_on_start: false
    # The model gate: a new fit is published (and saved) only if its relative velocity error
    # on its demonstrations, sqrt(sum |f(x) - v|^2 / sum |v|^2) (0 = exact, 1 = no better than
    # standing still), is at most this (> 0). Otherwise the previous model stays.
    gate_max_error: 0.95
    # ... and only if that error is at most this many times the current model's error on the
    # same demonstrations (or within 0.05 of it); 0.0 = no comparison (>= 0).
    gate_max_ratio: 1.5
    # Name of the demonstration ~/drop_demonstration forgets, as ~/list_demonstrations shows
    # it (or its bag's name in data_dir, demo_<k>).
    drop_name: ''
    # Added to the nice value of every trainer thread at start-up (0-19), so fits yield the CPU
    # to a control loop on the same machine; 0 = unchanged. Read-only.
    niceness: 10
    # Ed25519 private key (PEM, chmod 600) that every model saved and published is signed
    # with, with a model counter kept in <model_path>.counter; '' = models are not signed.
    # Read-only. See docs/security.md.
    model_key_file: ''
    # A Path on demonstrations with more poses is rejected, with the reason, before it is
    # deserialized (100000: 100 s at 1 kHz).
    max_demonstration_poses: 100000
