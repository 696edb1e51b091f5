# Parameters of motpose_node (ROS 2 params file):
#   ros2 run motpose motpose_node --ros-args --params-file config/node.yaml -p checkpoint:=/path/model.pt
# Topics: subscribes `image` (or `<image>/compressed`) and `camera_info`; publishes ~/poses,
# ~/detections, ~/detections_2d, ~/markers, ~/debug_image, ~/label_info (latched), /diagnostics.
# Remap the inputs, e.g. -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info
motpose_node:
  ros__parameters:
    # MOTPose checkpoint (.pt written by `motpose train`), loaded on configure.
    # "" = the shipped model, models/motpose_lite.pt.
    checkpoint: ""
    # Object catalogue YAML; "" = config/objects/ycbv.yaml (the 21 YCB-Video objects).
    catalog: ""
    # cpu, cuda or cuda:N. CUDA unavailable: a warning and the CPU.
    device: cpu
    # Minimum detection score in [0, 1]. Changeable at runtime.
    score_threshold: 0.5
    # Temporal window T in frames (current frame included); 0 = the model's trained window.
    # Cannot exceed the trained window. Until T frames have arrived, the available ones are fused.
    window: 0
    # Fuse the last T frames (TEFM/TOFM); false = single-frame inference.
    temporal_fusion: true
    # regressed (the pose head) or pnp (PnP on the predicted 2-D keypoints and the object box).
    pose_source: regressed
    # Reset the temporal buffer and the tracks when two consecutive image stamps are further
    # apart than this (seconds). Time going backwards or a frame_id / resolution change also
    # resets. Changeable at runtime.
    max_gap_s: 0.5
    # Image and camera_info subscription QoS: best_effort (sensor data) or reliable, keep last N.
    qos_reliability: best_effort
    qos_depth: 1
    # false (live): frames arriving while the model is busy are dropped (the newest is kept).
    # true (bag replay): every frame is queued and processed in order; use qos_reliability:
    # reliable and a larger qos_depth so that DDS does not drop frames either.
    lossless: false
    # Lossless mode: at most this many frames wait for the model (~1 MB each at 640x480 rgb8); a
    # frame arriving at a full queue is dropped with a warning (play the bag slower instead).
    queue_limit: 100
    # Subscribe to <image>/compressed (sensor_msgs/CompressedImage, jpeg/png) instead of image.
    compressed: false
    # Configure and activate on start (no lifecycle manager needed). false: wait for
    # lifecycle transitions (configure, activate) from a manager or `ros2 lifecycle set`.
    autostart: true
    # Informed detection (bin picking): the objects in the scene as names or ids, one entry per
    # instance, e.g. ["003_cracker_box", "003_cracker_box", "10"]. Other classes are never
    # predicted and no class gets more instances than listed. [] = every object of the catalogue.
    # Changeable at runtime (an unknown name is rejected and the old list stays).
    known_objects: []
