rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 32600000000
  files:
  - duration:
      nanoseconds: 32600000000
    message_count: 39
    path: gantry_c3d_0_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 39
  relative_file_paths:
  - gantry_c3d_0_0.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - topic_metadata:
      name: /ntrl/parameters
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
    message_count: 1
  - topic_metadata:
      name: /ntrl/cloud
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/PointCloud2
      type_description_hash: RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5
    message_count: 8
  - topic_metadata:
      name: /ntrl/training_status
      offered_qos_profiles: []
      serialization_format: cdr
      type: ntrl_msgs/msg/TrainingStatus
      type_description_hash: RIHS01_99bede6abff617425778dbff717db06edebd834a04bb0de667f74eddeae9bd09
    message_count: 0
  - topic_metadata:
      name: /ntrl/plan_events
      offered_qos_profiles: []
      serialization_format: cdr
      type: ntrl_msgs/msg/PlanEvent
      type_description_hash: RIHS01_3e9c0df87138afcdc1aaf602d9fd3f313888667c0efc6d778945ecfd41125aa4
    message_count: 30
  - topic_metadata:
      name: /ntrl/path
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Path
      type_description_hash: RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b
    message_count: 0
  version: 9
