rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    motpose.fps: '15.0'
    motpose.scene_id: '0'
    motpose.source: test_pick_bad/000000
    motpose.split: test_pick_bad
    motpose.start_ns: '1700000000000000000'
  duration:
    nanoseconds: 1933333333
  files:
  - duration:
      nanoseconds: 1933333333
    message_count: 120
    path: pick_untargeted.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 120
  relative_file_paths:
  - pick_untargeted.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 30
    topic_metadata:
      name: /camera/color/image_raw/compressed
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  - message_count: 30
    topic_metadata:
      name: /camera/color/camera_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CameraInfo
      type_description_hash: 
        RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275
  - message_count: 30
    topic_metadata:
      name: /ground_truth/detections
      offered_qos_profiles: []
      serialization_format: cdr
      type: vision_msgs/msg/Detection3DArray
      type_description_hash: 
        RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018
  - message_count: 30
    topic_metadata:
      name: /ground_truth/detections_2d
      offered_qos_profiles: []
      serialization_format: cdr
      type: vision_msgs/msg/Detection2DArray
      type_description_hash: 
        RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968
  version: 9
