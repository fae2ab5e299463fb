# Parameters of the ntrl planner node (ros2 run ntrl_ros planner --ros-args --params-file config/planner.yaml).
# Units: metres and seconds in the planning frame. Launch: launch/ntrl.launch.py.
ntrl_planner:
  ros__parameters:
    # Run directory to plan with (an `ntrl train` output, or the trainer's out_dir/latest);
    # '' = no model: every request gets NO_MODEL.
    run_dir: ntrl_runs/latest
    # Seconds between checks whether run_dir resolves to a new run (reloaded then); 0 = load once.
    watch_run_s: 2.0
    # Planner for requests that name none: mppi, gradient, fallback (MPPI, then RRT-Connect), rrtconnect, prm, fmm.
    default_planner: fallback
    # Seconds a request may plan when it says 0.
    default_planning_time: 5.0
    # Joint velocity limits (m/s): one value for every joint, or one per joint (x, y, z).
    max_velocity: [0.5]
    # Joint acceleration limit (m/s^2) for trapezoidal timing; 0 = constant velocity segments.
    max_acceleration: 0.0
    # frame_id of the returned trajectory and path.
    frame_id: world
    # Voxel edge (m) and change threshold of the obstacles subscription's accumulator.
    voxel: 0.02
    change_threshold: 0.05
    # Plan around obstacle clouds on top of the trained scene: the request's cloud, else the
    # latest from the obstacles topic (start, goal and path are checked against it too).
    use_obstacles: true
    # Radius (m) of the ball each obstacle point stands for; 0 = the voxel edge. The voxel filter
    # adds how far it moved points (at most a voxel diagonal), so no filtered cloud has gaps.
    obstacle_radius: 0.0
    # torch.compile the field when a run loads (5-30 s per load on a 2-core CPU, during which
    # requests wait). On a CPU the planners' small batches go through a numpy copy of the field
    # anyway, which is faster still (docs/RESULTS.md 2g); compiling pays only for large batches
    # or a GPU.
    compile: false
    # torch's threads in this process; 0 = torch's default (one per core). A plan's batches are
    # small, so more threads buy nothing on a quiet machine (2-core CPU), and while another
    # process such as the trainer keeps the cores busy they stall each other at every torch op:
    # beside a training run the gradient planner's mean on indoor_0 was 32 ms at 1 thread and
    # 218 ms at 2 (docs/RESULTS.md 4g).
    threads: 1
    # Directory for the node's rosbag2 (MCAP) log of plan events and paths; '' = no bag.
    bag_dir: ''
    # Seconds per bag file: a killed node loses at most the open file.
    bag_split_s: 5.0
