# Parameters of the megapose pose node (pose_node), every one with its default.
# Use: pose_node --ros-args --params-file <this file>   (or the launch file's params_file argument).
# Installed to share/megapose_ros/config/. '/**' applies to the node whatever its name or namespace.
# Live (ros2 param set while running): mode, n_refiner_iterations, track_refiner_iterations,
# score_threshold, lost_after_frames, low_score_frames, max_new_objects_per_frame, search_period_s,
# publish_overlay, publish_tf, remove_collision_objects_on_deactivate. The others are read at start.
/**:
  ros__parameters:
    # Folder of object meshes: <label>.ply|obj|... or <label>/<one mesh file> (required).
    meshes_dir: ""
    # Units of the mesh files: mm | m.
    mesh_units: "mm"
    # estimate: full estimate on every frame; track: refine each object from its previous pose, full
    # estimate only for new or lost objects. Live; whether frames may go without detections
    # (track_without_detections) is decided by the mode at start.
    mode: "estimate"
    # Torch device: cpu | cuda | cuda:N.
    device: "cpu"
    # Model: 'default' (the bundled one; with use_depth and no trained default installed, 'geometric'),
    # 'geometric' (training-free RGB-D: depth scoring + ICP, needs use_depth), 'random' (smoke test:
    # random ResNet-34 weights), 'random:<backbone_str>' (random weights of a smaller backbone, e.g.
    # random:resnet18_width=0.25) or an official name such as megapose-1.0-RGB (then its checkpoints are
    # read from models_dir).
    model: "default"
    # Training run folder of the coarse network (official layout: config.yaml + checkpoint.pth.tar, e.g.
    # written by megapose-train). Give both run folders or neither; together they replace `model`.
    coarse_run_dir: ""
    # Training run folder of the refiner network (see coarse_run_dir).
    refiner_run_dir: ""
    # Folder holding the official checkpoints (megapose-models/<run_id>/); empty = the estimator's
    # default.
    models_dir: ""
    # Coarse rotation hypotheses per detection: 72, 576 or 4608 (fewer is faster).
    so3_grid_size: 576
    # Best coarse hypotheses refined per detection; 0 = the model's default (1, or 5 for the multi-
    # hypothesis models).
    n_pose_hypotheses: 0
    # Network precision: auto (bf16 on CUDA and on CPUs with native bf16, else fp32) | fp32 | bf16.
    dtype: "auto"
    # Refiner iterations of a full estimate.
    n_refiner_iterations: 5
    # Refiner iterations per frame for a tracked object (mode track).
    track_refiner_iterations: 1
    # Mode track: an object whose pose score falls below this is re-initialised from its detection
    # (without one: held, then dropped, see low_score_frames).
    score_threshold: 0.3
    # Mode track: a tracked object is dropped after this many frames in a row whose detections have none
    # of its label (frames without any detections message do not count).
    lost_after_frames: 10
    # Mode track: a tracked object without a detection whose score falls below score_threshold is held
    # (kept at its last pose that passed, not published) for up to this many frames in a row before it is
    # dropped: a blurred or briefly occluded frame does not lose it. 0: dropped at the first such frame.
    # Live.
    low_score_frames: 2
    # Mode track: at most this many new objects get their (slow) full estimate per frame, the others on
    # the next frames while the ones found are tracked: the first pose comes after one estimate. 0: all at
    # once. Live.
    max_new_objects_per_frame: 1
    # Mode track: re-initialise an object when the IoU between its detection box and the box of its
    # projected pose is below this.
    reinit_iou_threshold: 0.3
    # Mode track: a frame (image + camera_info) whose detections do not arrive in time is still processed
    # for the objects already tracked (refiner only). False: every frame needs its detections.
    track_without_detections: true
    # Mode track with track_without_detections: a frame is processed without detections once a message of
    # any input stream stamped more than this (and more than sync_tolerance_s) after it has arrived. Keep
    # it above the detector's latency: detections arriving later than that are dropped as late.
    detections_timeout_s: 0.1
    # Mode track with track_without_detections, while objects are tracked: also process a frame without
    # detections once its image has waited this long (wall clock) for them, instead of until the next
    # frame arrives (lower latency with a live camera; detections arriving later are dropped as late).
    # Negative: off (stamp time only, as for a replayed bag).
    detections_wall_timeout_s: -1.0
    # Mode track, frames without detections: skip a frame that has waited more than half an input period
    # for the worker and serve the next one fresh (lower latency when processing takes about a frame
    # period). Only while processing takes under 1.2 input periods and never twice in a row, so at least 2
    # of 3 frames are still processed. False: always process the newest frame.
    skip_stale_frames: true
    # Also subscribe to depth (16UC1 mm or 32FC1 m) and give it to the estimator.
    use_depth: false
    # Where the objects to estimate come from: topic (a detector's Detection2DArray on `detections`) |
    # depth (no detector: the model finds its meshes in the depth image itself, publishes what it tried on
    # ~/proposals; needs use_depth and the geometric model).
    detections_source: "topic"
    # detections_source depth, mode track: the search for new objects runs again in the background this
    # often (and at once when a track is lost), while the objects found are tracked. Live.
    search_period_s: 2.0
    # detections_source depth: at most this many objects of each label are looked for.
    max_instances: 1
    # Only these labels are estimated (empty or unset = all).
    # labels: ["obj_000005", "obj_000008"]   (unset = every mesh of meshes_dir)
    # Detector class id -> mesh label: an inline YAML map ({"5": obj_000005, "cup": mug}) or the path of a
    # YAML file holding one; ids it does not name are taken as mesh labels. Published results carry the
    # mesh label. Empty: class ids are the mesh labels.
    label_map: ""
    # Largest stamp difference (s) between the image and the other streams of a set.
    sync_tolerance_s: 0.01
    # Messages kept per stream while waiting for a complete set.
    sync_queue_size: 10
    # Subscribe with reliable QoS instead of the sensor-data (best effort) profile.
    reliable_qos: false
    # Which camera_info matrix describes the image: auto (p, the rectified camera, when the distortion d
    # is non-zero: the image must then be the rectified one, e.g. image_rect; else k) | k | p.
    intrinsics: "auto"
    # Publish ~/overlay, the input image with the estimated objects drawn.
    publish_overlay: false
    # Publish each object as a TF frame on /tf: parent = the image's frame_id, stamp = the image stamp,
    # child = <tf_prefix><label> (further instances of a label: <tf_prefix><label>_2, _3, ... stable while
    # tracked).
    publish_tf: true
    # Prefix of the objects' TF child frames. Default: the node's namespace and name and a slash, e.g.
    # megapose/ (no namespace) or cam1/megapose/ (namespace /cam1).
    # tf_prefix: "megapose/"   (unset = <namespace>/<node name>/)
    # Configure and activate at start, as an unmanaged node. False: a managed node waiting in unconfigured
    # for its lifecycle transitions (configure loads meshes and model, activate subscribes and processes,
    # deactivate unsubscribes: no CPU, model and tracks kept).
    autostart: true
    # Publish each tracked object to MoveIt's planning scene: moveit_msgs/CollisionObject on
    # /collision_object (reliable), id = <tf_prefix><label>[_n], header = the image's, the mesh decimated
    # to at most 1000 triangles (metres); ADD on first sight, MOVE while tracked, REMOVE when the track is
    # lost, on ~/reset, on the lifecycle cleanup and shutdown, and when the node stops (SIGINT/SIGTERM).
    publish_collision_objects: false
    # Lifecycle deactivate REMOVEs the collision objects too (they are added again on the first frame
    # after activate). Default: kept while inactive, the objects are still there while the arm moves.
    # Live.
    remove_collision_objects_on_deactivate: false
    # Torch CPU threads (0 = torch default).
    num_threads: 0
    # Period of the /diagnostics message (s).
    diagnostics_period_s: 1.0
    # At most one warning per problem kind per this many seconds.
    warn_throttle_s: 5.0
