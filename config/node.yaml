# Parameters of motpose_node (ROS 2 params file):
#   ros2 run motpose motpose_node --ros-args --params-file config/node.yaml -p checkpoint:=/path/model.pt
# Topics: subscribes `image` (or `<image>/compressed`) and `camera_info`; publishes ~/poses,
# ~/detections, ~/detections_2d, ~/markers, ~/debug_image, ~/label_info (latched), /diagnostics.
# Remap the inputs, e.g. -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info
# `/**` applies the file to the node under any name or namespace (-r __node:=..., the launch file).
/**:
  ros__parameters:
    # MOTPose checkpoint (.pt written by `motpose train`), loaded on configure.
    # "" = the shipped model, models/motpose_lite.pt.
    checkpoint: ""
    # Object catalogue YAML; "" = config/objects/ycbv.yaml (the 21 YCB-Video objects).
    catalog: ""
    # cpu, cuda or cuda:N. CUDA unavailable: a warning and the CPU.
    device: cpu
    # Inference precision: auto (the precision the checkpoint was exported for, if it records one;
    # else bf16 where the hardware computes it natively: a CPU with AMX-BF16 / AVX512-BF16 or a bf16
    # GPU; fp32 elsewhere), fp32 or bf16 (on a CPU without bf16 units it runs emulated and slower,
    # with a warning). Takes effect at configure.
    precision: auto
    # Minimum detection score in [0, 1]. Changeable at runtime.
    score_threshold: 0.5
    # Same-class detections whose 2-D boxes overlap with an IoU above this are one object: only the
    # highest-scoring one is published (class-wise non-maximum suppression, before known_objects'
    # limits). In (0, 1]; 1 = no suppression. Changeable at runtime.
    duplicate_iou: 0.5
    # Temporal window T in frames (current frame included); 0 = the model's trained window.
    # Cannot exceed the trained window. Until T frames have arrived, the available ones are fused.
    window: 0
    # Fuse the last T frames (TEFM/TOFM); false = single-frame inference.
    temporal_fusion: true
    # regressed (the pose head) or pnp (PnP on the predicted 2-D keypoints and the object box).
    pose_source: regressed
    # Reset the temporal buffer and the tracks when two consecutive image stamps are further
    # apart than this (seconds) and than 2.5 measured frame periods (plus the frames the node
    # dropped itself): one frame lost on the way never resets. Time going backwards or a
    # frame_id / resolution change also resets. Changeable at runtime.
    max_gap_s: 0.5
    # Image and camera_info subscription QoS: auto, best_effort (sensor data) or reliable.
    # auto: lossless -> reliable; live -> reliable when every publisher of the image topic offers
    # reliable (a driver with the default QoS; no fragments lost between processes), best effort
    # otherwise (a driver with the sensor-data QoS), re-checked while active.
    qos_reliability: auto
    # History depth (keep last N); 0 = auto: 5 live (the node keeps only the newest frame, but a short
    # history lets no frame fall out of DDS while the callbacks wait for the GIL), queue_limit lossless.
    qos_depth: 0
    # false (live): frames arriving while the model is busy are dropped (the newest is kept).
    # true (bag replay): every frame is queued and processed in order, and the input QoS is
    # lossless too (auto: reliable, as deep as queue_limit); best_effort or a qos_depth below 10
    # with lossless is refused at startup.
    lossless: false
    # Lossless mode: at most this many frames wait for the model (~1 MB each at 640x480 rgb8); a
    # frame arriving at a full queue is dropped with a warning (play the bag slower instead).
    queue_limit: 100
    # Subscribe to <image>/compressed (sensor_msgs/CompressedImage, jpeg/png) instead of image.
    compressed: false
    # Configure and activate on start (no lifecycle manager needed). false: wait for
    # lifecycle transitions (configure, activate) from a manager or `ros2 lifecycle set`.
    autostart: true
    # Publish each detection on /tf (tf2_msgs/TFMessage) as the transform from the image's frame
    # (its optical frame, at the image's stamp) to `<class>_<id>`, e.g. 003_cracker_box_4 (the id
    # is the tracking id of ~/detections), for grasp stacks that look objects up in tf2.
    publish_tf: false
    # Informed detection (bin picking): the objects in the scene as names or ids, one entry per
    # instance, e.g. ["003_cracker_box", "003_cracker_box", "10"]. Other classes are never
    # predicted and no class gets more instances than listed. [] = every object of the catalogue.
    # Changeable at runtime (an unknown name is rejected and the old list stays).
    known_objects: []
