# egoallo_ros node parameters (the defaults; every node validates its values at start-up).
# Floats are written as floats (30.0, not 30): a double parameter given an integer is rejected.
# Keys use the `/**/<node>` form so they still match under a namespace remap.
#   egoallo_bringup --ros-args --params-file config/egoallo.yaml
#   ros2 launch egoallo_ros egoallo.launch.py            (real ROS installs)

/**/egoallo_pose:
  ros__parameters:
    input_type: pose_stamped          # pose_stamped | transform_stamped | odometry
    input_topic: /aria/device_pose
    input_queue_depth: 1000           # 1 s at 1 kHz (rides out diffusion windows)
    input_reliability: best_effort    # best_effort | reliable
    world_frame: world
    cpf_source: tf_static             # tf_static | parameter | identity
    device_frame: aria_device         # /tf_static parent ...
    cpf_frame: aria_cpf               # ... and child
    device_to_cpf_xyz: [0.0, 0.0, 0.0]        # with cpf_source: parameter
    device_to_cpf_xyzw: [0.0, 0.0, 0.0, 1.0]  # ROS order x, y, z, w
    rate_hz: 30.0
    max_gap_s: 0.5
    quat_tolerance: 0.01
    max_abs_position_m: 10000.0       # poses further from the origin are dropped
    max_speed_mps: 20.0               # faster head motion is a teleport: dropped ...
    resync_poses: 5                   # ... unless this many consistent poses confirm a break
    diagnostics_period_s: 1.0

/**/egoallo_estimator:
  ros__parameters:
    body_id: wearer
    world_frame: world
    cpf_pose_topic: egoallo/cpf_pose
    floor_topic: /aria/floor_height
    rate_hz: 30.0
    stream_mode: low_latency         # low_latency (hop 2, frames two at a time) | windowed (hop 16)
    # The preset gives the defaults of window, hop, lookahead, steps, warm_start, warm_steps,
    # t_restart, guidance, guidance_iters, live_skate_weight and seam_decay; set one here and
    # it wins over the preset, e.g.
    #   windowed: window 128, hop 16, lookahead 0, steps 10, warm_steps 4, t_restart 1000,
    #             guidance "off"
    #   low_latency: window 64, hop 2, lookahead 2, steps 10, warm_steps 1, t_restart 1000,
    #             guidance live, guidance_iters 1, live_skate_weight 30, seam_decay 0.7 (and
    #             sample_every 2, first_window 32: a stream's first frames come once 32 poses
    #             are in)
    threads: 1                        # torch intra-op threads; 1 is fastest on 2 busy cores
    backend: auto                     # ONNX Runtime (exported once, in the background), eager, onnx
    num_samples: 1
    seed: 0
    use_hands: false                  # guide with hand observations (needs guidance on)
    hand_source: images               # images (egoallo/hands/*), mps (MPS wrists) or both
    mps_wrist_topic: /aria/mps/wrist_and_palm
    hands_topic: egoallo/hands
    hand_guidance_mode: hamer_wrist   # or hamer_reproj2 (+ keypoint reprojection)
    hand_wait_s: 0.0                  # hold poses this long for late hands (replays: 10)
    cpf_frame: aria_cpf               # /tf_static frame for the CPF → camera extrinsic
    checkpoint: ""                    # "" = shipped default checkpoint
    body_model: ""                    # "" = shipped default body model
    # Live parameters (`ros2 param set` while running): guidance, hand_guidance_mode,
    # publish_tf, publish_joint_tf, publish_markers and the teleop frames, whose default is
    # teleop_<head|left_wrist|right_wrist>_<body_id> (set them here to override).
    #   teleop_head_frame: teleop_head_wearer
    publish_tf: true                  # false: no /tf at all
    publish_joint_tf: true            # false: only world -> body_<id> and the teleop frames
                                      # (robot_state_publisher does the joints)
    robot_state_publisher: ""         # with publish_joint_tf false: the node to give each URDF
    publish_markers: true
    urdf_beta_tolerance: 0.05
    max_queue: 4096
    pace_frames: true                 # frames >= 1/3 input period apart (no clumps)
    idle_flush_s: 1.0                 # no pose for this long: emit the partial last hop
    max_abs_position_m: 10000.0       # CPF poses and floor heights further out are dropped
    max_speed_mps: 20.0
    resync_poses: 3                   # CPF poses that confirm a stream break before a reset
    diagnostics_period_s: 1.0

/**/egoallo_image:
  ros__parameters:
    image_transport: compressed       # compressed | raw
    image_topic: /aria/camera_rgb/image/compressed
    camera_info_topic: /aria/camera_rgb/camera_info
    min_score: 0.5                    # live
    max_pixels: 16000000              # larger images are dropped before decoding
    image_queue: 1                    # images waiting for the detector (1: the newest only)
    image_rate_hz: 0.0                # camera rate for counting lost images (0: learned)
    max_gap_s: 1.0                    # a longer image stamp step is a pause, not lost images
    diagnostics_period_s: 1.0
