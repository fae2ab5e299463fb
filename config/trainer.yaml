# Parameters of the ntrl trainer node (ros2 run ntrl_ros trainer --ros-args --params-file config/trainer.yaml).
# Units: metres and seconds in the planning frame (frame_id). Launch: launch/ntrl.launch.py.
ntrl_trainer:
  ros__parameters:
    # PointCloud2 topic of the depth camera / lidar (remap or set to your driver's topic).
    cloud_topic: points
    # QoS of that subscription: sensor_data (best effort, depth 5: what camera drivers publish)
    # or reliable (with qos_depth), for a recorded bag played back reliably.
    qos: sensor_data
    qos_depth: 5
    # Planning frame; the joints x, y, z of the gantry are positions in it.
    frame_id: world
    # Static transform cloud frame -> planning frame (translation m, quaternion x y z w);
    # identity = the clouds already are in the planning frame.
    cloud_translation: [0.0, 0.0, 0.0]
    cloud_rotation: [0.0, 0.0, 0.0, 1.0]
    # Workspace corners: clouds are cropped to it and it is the trained scene's bounds.
    lower: [0.0, 0.0, 0.0]
    upper: [2.0, 2.0, 2.0]
    # Voxel edge of the cloud filter and of change detection (m).
    voxel: 0.05
    # Retrain when (voxels added + removed) / voxels at the last training exceeds this.
    change_threshold: 0.1
    # replace: each cloud is the whole scene (objects that leave are forgotten);
    # add: merge clouds (a camera that sweeps a static scene).
    accumulate: replace
    # Do not train on fewer occupied voxels than this (an empty or blocked view).
    min_points: 10
    # Radius (m) of the ball each cloud point stands for. The trained scene puts balls of this
    # radius plus half the voxel diagonal at the voxel centres, so they cover every cloud point.
    point_radius: 0.0
    # Start each retraining from the latest run's weights (faster to a good field after a small
    # change); false: every training starts from random weights.
    warm_start: true
    # Runs go to out_dir/run_NNN; out_dir/latest links to the newest complete one (the planner's run_dir).
    out_dir: ntrl_runs
    # Scene kind for the training defaults (c3d: a point robot in a 3D box workspace).
    kind: c3d
    # RunConfig overrides YAML (sections model, loss, speed, samples, train, roadmap); '' = the kind's defaults.
    run_config: ''
    # Epochs per training; 0 = the run config's (500). 200 take 2.5 min on a 2-core CPU (c3d, measured
    # 2026-12-16 with `ntrl train config/scenes/c3d_0.yaml --epochs 200`), less on a GPU.
    epochs: 200
    # Seed of sampling and training (equal clouds, equal runs).
    seed: 0
    # Rate of ntrl_msgs/TrainingStatus on training_status (Hz).
    status_rate: 1.0
    # Directory for the node's rosbag2 (MCAP) log; '' = no bag.
    bag_dir: ''
    # Seconds per bag file: a killed node loses at most the open file.
    bag_split_s: 5.0
    # Keep every Nth cloud in the bag (clouds are large).
    bag_cloud_every: 5
