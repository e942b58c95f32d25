"""ROS 2 node: 6D poses of known meshes from an image, its camera_info and 2D detections (MegaPose).

Subscribes (relative names, remappable): image (sensor_msgs/Image), camera_info (sensor_msgs/CameraInfo),
detections (vision_msgs/Detection2DArray), depth (sensor_msgs/Image, only with use_depth). The streams are
matched by header stamp; a single worker thread processes the newest complete set (older ones are dropped
and counted) and publishes, each with the header of the input image, on node-relative names (the default
node name `megapose` without a namespace gives /megapose/poses; in namespace /cam1, /cam1/megapose/poses),
while active (a lifecycle node, see megapose_ros.lifecycle, that configures and activates itself with
autostart, the default):
  ~/poses       geometry_msgs/PoseStamped, one per object per processed frame
  ~/objects/<label>[_n]/pose  geometry_msgs/PoseStamped, one topic per tracked instance (instance_topics)
  ~/detections  vision_msgs/Detection3DArray
  ~/markers     visualization_msgs/MarkerArray
  ~/overlay     sensor_msgs/Image (with publish_overlay)
  /tf           tf2_msgs/TFMessage, a frame per object (with publish_tf; see frame_names)
  /collision_object  moveit_msgs/CollisionObject (with publish_collision_objects; see collision_scene)
and /diagnostics (diagnostic_msgs/DiagnosticArray) every second. Service ~/reset (std_srvs/Trigger)
forgets the tracks. Bad input never stops the node: the frame is skipped, a throttled warning names the
problem and the diagnostics count it.

In mode track with track_without_detections (the default), detections are optional: a frame whose
detections have not arrived detections_timeout_s (of stamp time) after it is processed without them, for
the objects already tracked (refiner only), so a detector slower than the camera still gives a pose per
frame. A frame with detections is never replaced by a newer one without while it waits for the worker.
With skip_stale_frames (the default), a tracked frame without detections that waited more than half an
input period for the worker is skipped for the next one, which is then served fresh: a worker about as
fast as the camera would otherwise serve every frame up to a period late (see flow.StaleFrameGate).
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections import Counter
from functools import partial
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import Detection2DArray, Detection3DArray
from visualization_msgs.msg import MarkerArray

from megapose_core.geometry.camera import image_geometry_problem
from megapose_core.object_symmetries import SymmetricPoseFilter, load_symmetries
from megapose_core.openmp_env import prefer_short_openmp_spin
from megapose_ros.flow import HeapTrimmer, KeyedThrottle, LatestSlot, RateMeter, StaleFrameGate
from megapose_ros.collision_scene import CollisionScene
from megapose_ros.frame_names import InstanceFrameNames, node_frame_prefix
from megapose_ros.instance_topics import InstancePublishers
from megapose_ros.lifecycle import ManagedPoseNode
from megapose_ros.label_map import map_label, parse_label_map
from megapose_ros.overlay import draw_overlay
from megapose_ros.time_sync import ApproximateTimeSync, stamp_ns
from megapose_ros.tracking import PoseTracker
from msg_adapters.camera_info import INTRINSICS_SOURCES, camera_info_has_distortion, camera_info_intrinsics
from msg_adapters.depth_checks import depth_problems
from msg_adapters.detections import detections_to_boxes_checked
from msg_adapters.diagnostics import make_diagnostic_array
from msg_adapters.image import depth_to_numpy, image_to_numpy, numpy_to_image
from msg_adapters.markers import MeshResource, poses_to_marker_array
from msg_adapters.poses import ObjectPose, pose_to_msg, poses_to_detection3d_array
from msg_adapters.tf import poses_to_tf_message

NODE_NAME = "megapose"
SO3_GRID_SIZES = (72, 512, 576, 4608)  # megapose_core.hypotheses.SO3_GRID_SIZES (+ 512, an alias of 576)
SYNC_POLL_PERIOD_S = 0.003  # how often the wall-clock detections timeout is checked (when on)
IMAGE_QUEUE_DEPTH = 2   # DDS history depth of the image and depth subscriptions (see __init__)
HEAP_TRIM_PERIOD_S = 5.0  # free C-heap pages go back to the system this often (flow.HeapTrimmer)
COLLISION_MESH_MAX_FACES = 1000  # triangles of a planning-scene mesh (collision checks scale with it)
SHUTDOWN_JOIN_S = 1.0  # the worker gets this long to finish its frame; SIGINT/SIGTERM exit within 2 s

# name -> (default, description). Types follow the defaults; `labels` is a string array.
PARAMETERS: dict[str, tuple[Any, str]] = {
    "meshes_dir": ("", "Folder of object meshes: <label>.ply|obj|... or <label>/<one mesh file> (required)."),
    "mesh_units": ("mm", "Units of the mesh files: mm | m."),
    "mode": ("estimate", "estimate: full estimate on every frame; track: refine each object from its previous "
             "pose, full estimate only for new or lost objects. Live; whether frames may go without detections "
             "(track_without_detections) is decided by the mode at start."),
    "device": ("cpu", "Torch device: cpu | cuda | cuda:N."),
    "model": ("default", "Model: 'default' (the bundled one; with use_depth and no trained default installed, "
              "'geometric'), 'geometric' (training-free RGB-D: depth scoring + ICP, needs use_depth), 'random' "
              "(smoke test: random ResNet-34 weights), "
              "'random:<backbone_str>' (random weights of a smaller backbone, e.g. random:resnet18_width=0.25) or an "
              "official name such as megapose-1.0-RGB (then its checkpoints are read from models_dir)."),
    "coarse_run_dir": ("", "Training run folder of the coarse network (official layout: config.yaml + "
                       "checkpoint.pth.tar, e.g. written by megapose-train). Give both run folders or neither; "
                       "together they replace `model`."),
    "refiner_run_dir": ("", "Training run folder of the refiner network (see coarse_run_dir)."),
    "models_dir": ("", "Folder holding the official checkpoints (megapose-models/<run_id>/); empty = the "
                   "estimator's default."),
    "so3_grid_size": (576, "Coarse rotation hypotheses per detection: 72, 576 or 4608 (fewer is faster)."),
    "n_pose_hypotheses": (0, "Best coarse hypotheses refined per detection; 0 = the model's default (1, or 5 "
                          "for the multi-hypothesis models)."),
    "dtype": ("auto", "Network precision: auto (bf16 on CUDA and on CPUs with native bf16, else fp32) | fp32 | "
              "bf16."),
    "n_refiner_iterations": (5, "Refiner iterations of a full estimate."),
    "track_refiner_iterations": (1, "Refiner iterations per frame for a tracked object (mode track)."),
    "score_threshold": (0.3, "Mode track: an object whose pose score falls below this is re-initialised from "
                        "its detection (without one: held, then dropped, see low_score_frames)."),
    "lost_after_frames": (10, "Mode track: a tracked object is dropped after this many frames in a row "
                          "whose detections have none of its label (frames without any detections message do "
                          "not count)."),
    "low_score_frames": (2, "Mode track: a tracked object without a detection whose score falls below "
                         "score_threshold is held (kept at its last pose that passed, not published) for up to "
                         "this many frames in a row before it is dropped: a blurred or briefly occluded frame "
                         "does not lose it. 0: dropped at the first such frame. Live."),
    "max_new_objects_per_frame": (1, "Mode track: at most this many new objects get their (slow) full estimate "
                                  "per frame, the others on the next frames while the ones found are tracked: "
                                  "the first pose comes after one estimate. 0: all at once. Live."),
    "reinit_iou_threshold": (0.3, "Mode track: re-initialise an object when the IoU between its detection box "
                             "and the box of its projected pose is below this."),
    "track_without_detections": (True, "Mode track: a frame (image + camera_info) whose detections do not "
                                 "arrive in time is still processed for the objects already tracked (refiner "
                                 "only). False: every frame needs its detections."),
    "detections_timeout_s": (0.1, "Mode track with track_without_detections: a frame is processed without "
                             "detections once a message of any input stream stamped more than this (and more "
                             "than sync_tolerance_s) after it has arrived. Keep it above the detector's "
                             "latency: detections arriving later than that are dropped as late."),
    "detections_wall_timeout_s": (-1.0, "Mode track with track_without_detections, while objects are tracked: "
                                  "also process a frame without detections once its image has waited this long "
                                  "(wall clock) for them, instead of until the next frame arrives (lower latency "
                                  "with a live camera; detections arriving later are dropped as late). "
                                  "Negative: off (stamp time only, as for a replayed bag)."),
    "skip_stale_frames": (True, "Mode track, frames without detections: skip a frame that has waited more than "
                          "half an input period for the worker and serve the next one fresh (lower latency when "
                          "processing takes about a frame period). Only while processing takes under 1.2 input "
                          "periods and never twice in a row, so at least 2 of 3 frames are still processed. "
                          "False: always process the newest frame."),
    "use_depth": (False, "Also subscribe to depth (16UC1 mm or 32FC1 m) and give it to the estimator."),
    "labels": (Parameter.Type.STRING_ARRAY, "Only these labels are estimated (empty or unset = all)."),
    "label_map": ("", "Detector class id -> mesh label: an inline YAML map ({\"5\": obj_000005, \"cup\": mug}) or "
                  "the path of a YAML file holding one; ids it does not name are taken as mesh labels. Published "
                  "results carry the mesh label. Empty: class ids are the mesh labels."),
    "sync_tolerance_s": (0.01, "Largest stamp difference (s) between the image and the other streams of a set."),
    "sync_queue_size": (10, "Messages kept per stream while waiting for a complete set."),
    "reliable_qos": (False, "Subscribe with reliable QoS instead of the sensor-data (best effort) profile."),
    "intrinsics": ("auto", "Which camera_info matrix describes the image: auto (p, the rectified camera, when "
                   "the distortion d is non-zero: the image must then be the rectified one, e.g. image_rect; "
                   "else k) | k | p."),
    "publish_overlay": (False, "Publish ~/overlay, the input image with the estimated objects drawn."),
    "publish_tf": (True, "Publish each object as a TF frame on /tf: parent = the image's frame_id, stamp = the image "
                   "stamp, child = <tf_prefix><label> (further instances of a label: <tf_prefix><label>_2, _3, "
                   "... stable while tracked)."),
    "tf_prefix": ("megapose/", "Prefix of the objects' TF child frames. Default: the node's namespace and name "
                  "and a slash, e.g. megapose/ (no namespace) or cam1/megapose/ (namespace /cam1)."),
    "autostart": (True, "Configure and activate at start, as an unmanaged node. False: a managed node waiting in "
                  "unconfigured for its lifecycle transitions (configure loads meshes and model, activate "
                  "subscribes and processes, deactivate unsubscribes: no CPU, model and tracks kept)."),
    "publish_collision_objects": (False, "Publish each tracked object to MoveIt's planning scene: "
                                  "moveit_msgs/CollisionObject on /collision_object (reliable), id = "
                                  "<tf_prefix><label>[_n], header = the image's, the mesh decimated to at most "
                                  f"{COLLISION_MESH_MAX_FACES} triangles (metres); ADD on first sight, MOVE while "
                                  "tracked, REMOVE when the track is lost, on ~/reset and on the lifecycle cleanup."),
    "num_threads": (0, "Torch CPU threads (0 = torch default)."),
    "diagnostics_period_s": (1.0, "Period of the /diagnostics message (s)."),
    "warn_throttle_s": (5.0, "At most one warning per problem kind per this many seconds."),
}


# Parameters whose default follows the node's namespace and name (PARAMETERS gives it for the default node
# name without a namespace): the params file leaves them unset.
NAMESPACED_DEFAULTS = ("tf_prefix",)

# Parameters that `ros2 param set` may change while the node runs (validated by _on_set_parameters); the
# others are read once at start and refused at run time.
LIVE_PARAMETERS = ("score_threshold", "n_refiner_iterations", "track_refiner_iterations", "mode", "publish_overlay",
                   "publish_tf", "lost_after_frames", "low_score_frames", "max_new_objects_per_frame")


class ConfigError(ValueError):
    """A parameter value the node cannot run with."""


class PoseNode(ManagedPoseNode):
    """Parameters, subscriptions, stamp sync, one worker thread, publishers, ~/reset and diagnostics; a
    lifecycle node (see megapose_ros.lifecycle) that starts itself with `autostart`."""

    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        for name, (default, description) in PARAMETERS.items():
            if name == "tf_prefix":
                default = node_frame_prefix(self.get_namespace(), self.get_name())
            live = name in LIVE_PARAMETERS
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description + ("" if live else " (read at start: changing it needs a restart)")))
        self.cfg = self._read_config()

        # Statistics, shared between the callbacks, the worker and the diagnostics timer.
        self._lock = threading.Lock()
        self._image_rate, self._output_rate = RateMeter(), RateMeter()
        self._problems: Counter = Counter()
        self._last_error, self._last_error_time = "", 0.0
        self._frames_processed = 0
        self._latency_s = self._processing_s = float("nan")
        # Where latency goes: stamp -> image callback (transport), callback -> worker start (queue).
        self._image_arrival_ns: dict[int, int] = {}   # stamp -> wall time of the image callback (bounded)
        self._input_delay_s = self._queue_wait_s = float("nan")
        self._n_objects = 0
        self._waiting = 0   # new objects whose first estimate waits for a later frame
        self._stage = ""  # of the last processed frame: estimate | track | track+estimate | idle
        self._last_frame_stamp_ns = -1
        self._steps: Counter = Counter()  # estimate_steps, track_steps, frames_without_detections
        self._events: Counter = Counter()  # PoseTracker events, summed over the frames
        self._model_name = (f"{Path(self.cfg['coarse_run_dir']).name}+{Path(self.cfg['refiner_run_dir']).name}"
                            if self.cfg["coarse_run_dir"] else self.cfg["model"])
        self._model_note = ""   # why the model running is not the one asked for (diagnostics)
        self._state = "starting"  # starting | unconfigured | loading | ready | failed
        self._throttle = KeyedThrottle(self.cfg["warn_throttle_s"])

        # Inputs: sync -> one-slot mailbox -> worker.
        streams = ["image", "camera_info", "detections"] + (["depth"] if self.cfg["use_depth"] else [])
        self._detections_optional = self.cfg["mode"] == "track" and self.cfg["track_without_detections"]
        self._sync = ApproximateTimeSync(streams, self.cfg["sync_tolerance_s"], self.cfg["sync_queue_size"],
                                         optional=["detections"] if self._detections_optional else [],
                                         optional_timeout_s=self.cfg["detections_timeout_s"],
                                         optional_wall_timeout_s=(self.cfg["detections_wall_timeout_s"]
                                                                  if self.cfg["detections_wall_timeout_s"] >= 0
                                                                  and self._detections_optional else None))
        self._sync.optional_wall_enabled = False   # nothing tracked yet: wait for detections
        self._slot = LatestSlot()
        self._stale_gate = StaleFrameGate() if self.cfg["mode"] == "track" and self.cfg["skip_stale_frames"] else None
        if self.cfg["reliable_qos"]:
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        else:
            qos = qos_profile_sensor_data
        # The image streams keep only the newest IMAGE_QUEUE_DEPTH samples in DDS: Fast DDS keeps a buffer of
        # the largest sample's size for each sample it ever held at once (its payload pool only grows), so a
        # deeper queue is megabytes that stay after the first time the node falls behind; the sync's own
        # queues (sync_queue_size) still hold the frames that wait for slower streams.
        image_qos = QoSProfile(depth=IMAGE_QUEUE_DEPTH, reliability=qos.reliability, history=qos.history,
                               durability=qos.durability)
        types = {"image": Image, "camera_info": CameraInfo, "detections": Detection2DArray, "depth": Image}
        # Created on activate, destroyed on deactivate (megapose_ros.lifecycle).
        self._subscription_specs = [(types[s], s, partial(self._on_message, s),
                                     image_qos if s in ("image", "depth") else qos) for s in streams]
        self._subs: list = []

        # Outputs.
        self._pub_pose = self.create_publisher(PoseStamped, "~/poses", 10)
        self._pub_det = self.create_publisher(Detection3DArray, "~/detections", 10)
        self._pub_markers = self.create_publisher(MarkerArray, "~/markers", 10)
        self._pub_overlay = None   # created when publish_overlay is (or becomes) true
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # /tf as tf2_ros' TransformBroadcaster publishes it (reliable, depth 100).
        self._pub_tf = self.create_publisher(TFMessage, "/tf", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self._frame_names = InstanceFrameNames(self.cfg["tf_prefix"])
        self._instance_names = InstanceFrameNames("")   # ~/objects/<label>[_n]/pose (instance_topics)
        self._instance_pubs = InstancePublishers(lambda topic: self.create_publisher(PoseStamped, topic, 10))
        self._collision_scene = CollisionScene()
        self._collision_meshes: dict = {}   # label -> shape_msgs/Mesh, loaded by the worker
        self._last_header = None
        self._pub_collision = (self.create_publisher(_collision_object_type(), "/collision_object",
                                                     QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
                               if self.cfg["publish_collision_objects"] else None)
        self._marker_ids: set[int] = set()
        self._distortion_warned = False
        self._intrinsics_used = ""   # of the last camera_info: k | p (diagnostics)
        self._unmatched_seen: Counter = Counter()   # sync.stats.unmatched already reported
        self._mesh_resources: dict = {}

        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._reset_requested = threading.Event()
        self._srv_reset = self.create_service(Trigger, "~/reset", self._on_reset)
        self._diag_timer = self.create_timer(self.cfg["diagnostics_period_s"], self._publish_diagnostics)

        self._stop = threading.Event()   # of the current worker (started on configure)
        self._loaded = threading.Event()
        self._heap_trimmer = HeapTrimmer(HEAP_TRIM_PERIOD_S)
        self._tracker = None
        self._worker: threading.Thread | None = None
        if self.cfg["autostart"]:
            self.start_autostart()
        else:
            self._state = "unconfigured"
            self.get_logger().info("autostart is off: waiting for the lifecycle transitions configure, activate")
        self.get_logger().info(
            f"mode={self.cfg['mode']} model={self._model_name} device={self.cfg['device']} inputs={streams} "
            f"({'reliable' if self.cfg['reliable_qos'] else 'sensor-data'} QoS"
            f"{', detections optional' if self._detections_optional else ''})")

    # ----------------------------------------------------------------- configuration
    def _read_config(self) -> dict[str, Any]:
        cfg = {}
        for name in PARAMETERS:
            try:
                cfg[name] = self.get_parameter(name).value
            except ParameterUninitializedException:  # declared by type only (labels) and not set
                cfg[name] = None
        cfg["labels"] = [str(x) for x in (cfg["labels"] or []) if str(x)]
        for name in ("models_dir", "coarse_run_dir", "refiner_run_dir"):
            cfg[name] = cfg[name] or None
        checks = [
            (bool(cfg["meshes_dir"]), "meshes_dir is required"),
            (cfg["mesh_units"] in ("mm", "m"), f"mesh_units must be mm or m, got {cfg['mesh_units']!r}"),
            (cfg["mode"] in ("estimate", "track"), f"mode must be estimate or track, got {cfg['mode']!r}"),
            (cfg["device"] == "cpu" or str(cfg["device"]).startswith("cuda"),
             f"device must be cpu, cuda or cuda:N, got {cfg['device']!r}"),
            (bool(cfg["coarse_run_dir"]) == bool(cfg["refiner_run_dir"]),
             "give both coarse_run_dir and refiner_run_dir, or neither"),
            (cfg["model"] != "geometric" or cfg["use_depth"] or bool(cfg["coarse_run_dir"]),
             "model geometric scores poses against the depth image: set use_depth:=true (and remap depth to "
             "the depth stream registered to the colour image)"),
            (cfg["so3_grid_size"] in SO3_GRID_SIZES,
             f"so3_grid_size must be one of {SO3_GRID_SIZES}, got {cfg['so3_grid_size']}"),
            (cfg["n_pose_hypotheses"] >= 0, "n_pose_hypotheses must be >= 0 (0 = the model's default)"),
            (cfg["dtype"] in ("auto", "fp32", "bf16"), f"dtype must be auto, fp32 or bf16, got {cfg['dtype']!r}"),
            (cfg["intrinsics"] in INTRINSICS_SOURCES,
             f"intrinsics must be one of {', '.join(INTRINSICS_SOURCES)}, got {cfg['intrinsics']!r}"),
            (cfg["n_refiner_iterations"] >= 0, "n_refiner_iterations must be >= 0"),
            (cfg["track_refiner_iterations"] >= 0, "track_refiner_iterations must be >= 0"),
            (cfg["lost_after_frames"] >= 1, "lost_after_frames must be >= 1"),
            (cfg["low_score_frames"] >= 0, "low_score_frames must be >= 0"),
            (cfg["max_new_objects_per_frame"] >= 0, "max_new_objects_per_frame must be >= 0"),
            (0.0 <= cfg["reinit_iou_threshold"] <= 1.0, "reinit_iou_threshold must be in [0, 1]"),
            (cfg["sync_tolerance_s"] >= 0, "sync_tolerance_s must be >= 0"),
            (cfg["detections_timeout_s"] >= 0, "detections_timeout_s must be >= 0"),
            (cfg["sync_queue_size"] >= 1, "sync_queue_size must be >= 1"),
            (cfg["num_threads"] >= 0, "num_threads must be >= 0"),
            (cfg["diagnostics_period_s"] > 0, "diagnostics_period_s must be > 0"),
        ]
        try:
            cfg["label_map_parsed"] = parse_label_map(cfg["label_map"])
        except ValueError as e:
            checks.append((False, str(e)))
        errors = [msg for ok, msg in checks if not ok]
        if errors:
            raise ConfigError("; ".join(errors))
        return cfg

    # ----------------------------------------------------------------- problems
    def _problem(self, kind: str, text: str, warn: bool = True) -> None:
        """Count a problem of `kind`, keep it as the last error, warn at most once per throttle period."""
        with self._lock:
            self._problems[kind] += 1
            self._last_error, self._last_error_time = f"{kind}: {text}", time.monotonic()
        if warn and self._throttle.allow(kind):
            n = self._throttle.take_suppressed(kind)
            self.get_logger().warning(f"{kind}: {text}" + (f" ({n} similar since the last warning)" if n else ""))

    # ----------------------------------------------------------------- live parameters
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Accept changes of LIVE_PARAMETERS with valid values (applied at the next frame); refuse the rest."""
        checks = {
            "score_threshold": (lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
            "n_refiner_iterations": (lambda v: v >= 0, "must be >= 0"),
            "track_refiner_iterations": (lambda v: v >= 0, "must be >= 0"),
            "mode": (lambda v: v in ("estimate", "track"), "must be estimate or track"),
            "lost_after_frames": (lambda v: v >= 1, "must be >= 1"),
            "low_score_frames": (lambda v: v >= 0, "must be >= 0"),
            "max_new_objects_per_frame": (lambda v: v >= 0, "must be >= 0"),
        }
        for p in params:
            if p.name not in LIVE_PARAMETERS:
                return SetParametersResult(successful=False, reason=(
                    f"{p.name} is read at start (meshes, model, device, inputs...): restart the node to change it; "
                    f"live parameters: {', '.join(LIVE_PARAMETERS)}"))
            check = checks.get(p.name)
            if check is not None and not check[0](p.value):
                return SetParametersResult(successful=False, reason=f"{p.name} {check[1]}, got {p.value!r}")
        for p in params:
            self.cfg[p.name] = p.value
            tracker = self._tracker
            if tracker is not None and hasattr(tracker, p.name):
                setattr(tracker, p.name, type(getattr(tracker, p.name))(p.value))
            self.get_logger().info(f"parameter {p.name} = {p.value!r}")
        return SetParametersResult(successful=True)

    # ----------------------------------------------------------------- callbacks
    def _on_message(self, stream: str, msg: Any) -> None:
        if stream == "image":
            self._image_rate.tick()
            try:
                if self._stale_gate is not None:
                    self._stale_gate.arrived(time.monotonic())
                with self._lock:
                    self._image_arrival_ns[stamp_ns(msg)] = time.time_ns()
                    while len(self._image_arrival_ns) > 64:
                        del self._image_arrival_ns[next(iter(self._image_arrival_ns))]
            except Exception:
                pass   # no stamp: the sync reports it
        try:
            match = self._sync.push(stream, msg)
        except Exception as e:  # e.g. a message without a header stamp
            self._problem("sync", f"{stream}: {type(e).__name__}: {e}")
            return
        self._report_unmatched()
        if match is not None:
            # A frame with detections is not replaced by a newer one without while it waits for the worker.
            self._slot.put(match, priority=int("detections" in match))

    def _report_unmatched(self) -> None:
        """Name the stream whose stamps match no image (sync.stats.unmatched grew): problems_<stream>_stamp."""
        stats = self._sync.stats
        for stream, n in list(stats.unmatched.items()):
            if n > self._unmatched_seen[stream]:
                self._unmatched_seen[stream] = n
                offset = stats.nearest_offset_s.get(stream)
                self._problem(f"{stream}_stamp", (
                    f"images dropped: no {stream} message stamped within sync_tolerance_s "
                    f"({self.cfg['sync_tolerance_s']} s) of them ("
                    + (f"nearest {stream} stamp {offset:+.3f} s off" if offset is not None else f"no {stream} queued")
                    + f"); the {stream} stream must carry the stamp of the image it belongs to"))

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._reset_requested.set()
        response.success = True
        response.message = "tracks are forgotten before the next frame"
        return response

    # ----------------------------------------------------------------- worker
    def _setup_estimator(self) -> None:
        """Runs in the worker thread: imports and creates the estimator (slow: loads the networks)."""
        cfg = self.cfg
        # Lazy: heavy (torch, renderer), and the node module must import without it.
        from megapose_core.inference.estimator import Detection, PoseEstimator
        from megapose_core.meshes import find_mesh_files
        labels = None  # all the meshes of the folder
        if cfg["labels"]:
            available = find_mesh_files(cfg["meshes_dir"])
            unknown = [l for l in cfg["labels"] if l not in available]
            if unknown:
                self._problem("config", f"labels {unknown} have no mesh in {cfg['meshes_dir']}")
            labels = [l for l in cfg["labels"] if l in available]
            if not labels:
                raise ConfigError(f"none of the labels {cfg['labels']} has a mesh in {cfg['meshes_dir']}")
        model = cfg["model"]
        if not cfg["coarse_run_dir"]:
            from megapose_core.models.embedded import resolve_default_model
            model, note = resolve_default_model(model, cfg["use_depth"])
            if note:
                self._model_note = note
                self.get_logger().warning(f"model:={cfg['model']}: {note}")
        settings = {"so3_grid_size": cfg["so3_grid_size"]}
        if cfg["n_pose_hypotheses"] > 0:
            settings["n_pose_hypotheses"] = cfg["n_pose_hypotheses"]
        est = PoseEstimator.create(meshes_dir=cfg["meshes_dir"], mesh_units=cfg["mesh_units"], model=model,
                                   models_dir=cfg["models_dir"], device=cfg["device"], use_depth=cfg["use_depth"],
                                   labels=labels, dtype=cfg["dtype"], num_threads=cfg["num_threads"] or None,
                                   coarse_run_dir=cfg["coarse_run_dir"], refiner_run_dir=cfg["refiner_run_dir"],
                                   **settings)
        self._model_name = str(getattr(est, "model_name", model))
        if getattr(est, "requires_depth", False) and not cfg["use_depth"]:
            raise ConfigError(f"model {self._model_name!r} needs depth: set use_depth:=true")
        self._tracker = PoseTracker(
            est, mode=cfg["mode"], score_threshold=cfg["score_threshold"], lost_after_frames=cfg["lost_after_frames"],
            reinit_iou_threshold=cfg["reinit_iou_threshold"], n_refiner_iterations=cfg["n_refiner_iterations"],
            track_refiner_iterations=cfg["track_refiner_iterations"],
            max_new_objects_per_frame=cfg["max_new_objects_per_frame"], low_score_frames=cfg["low_score_frames"],
            make_detection=Detection)
        self._mesh_resources = self._find_mesh_resources()
        self._symmetric_poses = SymmetricPoseFilter(self._load_symmetries(list(est.labels)))
        if self._pub_collision is not None:
            self._collision_meshes = self._load_collision_meshes(list(est.labels))

    def _load_collision_meshes(self, labels: list[str]) -> dict:
        """label -> shape_msgs/Mesh (metres, at most COLLISION_MESH_MAX_FACES triangles)."""
        from megapose_core.meshes import find_mesh_files, load_mesh, simplified_mesh
        from msg_adapters.collision_objects import mesh_to_shape_msg
        files = find_mesh_files(self.cfg["meshes_dir"])
        out = {}
        for label in labels:
            if label not in files:
                continue
            mesh = simplified_mesh(load_mesh(files[label], label, self.cfg["mesh_units"]), COLLISION_MESH_MAX_FACES)
            out[label] = mesh_to_shape_msg(mesh.vertices, mesh.faces)
        return out

    def _load_symmetries(self, labels: list[str]) -> dict:
        """Symmetries of the labels from meshes_dir (models_info.json, symmetries.yaml); {} on a problem."""
        from megapose_core.meshes import UNIT_SCALES
        try:
            symmetries = load_symmetries(self.cfg["meshes_dir"], labels, UNIT_SCALES[self.cfg["mesh_units"]])
        except ValueError as e:
            self._problem("config", f"symmetries not used: {e}")
            return {}
        if symmetries:
            self.get_logger().info(f"symmetric labels (published poses do not flip): {sorted(symmetries)}")
        return symmetries

    def _find_mesh_resources(self) -> dict:
        """label -> MeshResource (file:// URI and scale) for the RViz markers; {} (cubes) if not found."""
        from megapose_core.meshes import UNIT_SCALES, find_mesh_files
        try:
            files = find_mesh_files(self.cfg["meshes_dir"])
        except ValueError:
            return {}
        scale = UNIT_SCALES[self.cfg["mesh_units"]]
        return {label: MeshResource(path.resolve().as_uri(), scale) for label, path in files.items()}

    # ----------------------------------------------------------------- lifecycle hooks (megapose_ros.lifecycle)
    def _subscribe(self) -> None:
        if not self._subs:
            self._subs = [self.create_subscription(*spec) for spec in self._subscription_specs]

    def _unsubscribe(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []

    def _start_worker(self) -> threading.Event:
        """A new worker thread that loads the estimator, then processes frames; returns its stop event."""
        self._stop, self._slot, self._loaded = threading.Event(), LatestSlot(), threading.Event()
        self._worker = threading.Thread(target=self._worker_main, args=(self._stop, self._slot),
                                        name="megapose_worker", daemon=True)
        self._worker.start()
        return self._stop

    def _stop_worker(self) -> bool:
        """Stop the worker (see `stop`) and forget the estimator and the tracks."""
        ended = self.stop()
        self._tracker = None
        self._state = "unconfigured"
        return ended

    def _worker_main(self, stop: threading.Event, slot: LatestSlot) -> None:
        self._state = "loading"
        try:
            self._setup_estimator()
        except Exception as e:  # the node stays up and reports it
            self._state = "failed"
            self._problem("estimator_setup", f"{type(e).__name__}: {e}", warn=False)
            self.get_logger().error(f"estimator setup failed, no poses will be published: {type(e).__name__}: {e}")
            self._loaded.set()
            return
        self._state = "ready"
        self._loaded.set()
        self.get_logger().info("estimator ready")
        wall_rule = self._sync.optional_wall_timeout_s is not None
        while not stop.is_set():
            # With the wall-clock detections timeout the idle worker itself checks the sync every few ms
            # (no executor timer: that would cost the executor thread CPU at every tick); not while inactive.
            polling = wall_rule and self._sync.optional_wall_enabled and bool(self._subs)
            frame = slot.get(timeout=SYNC_POLL_PERIOD_S if polling else 0.2)
            if frame is None and polling:
                frame = self._sync.poll()
            if frame is None:
                continue
            if self._reset_requested.is_set():
                self._reset_requested.clear()
                self._tracker.reset()
                self._frame_names.reset()
                self._instance_names.reset()
                self._symmetric_poses.reset()
                self._publish_collision_ops(self._collision_scene.clear())
                self.get_logger().info("tracks reset")
            elif self._skip_stale(frame):
                continue
            t0 = time.monotonic()
            try:
                self._process(frame)
            except Exception as e:  # last line of defence: never let the worker die
                self._problem("internal", f"{type(e).__name__}: {e}")
            if self._stale_gate is not None:
                self._stale_gate.processed(time.monotonic() - t0)
            self._heap_trimmer.maybe_trim()  # after publishing: off the latency path of this frame
            # The wall-clock rule only serves frames that the tracker can use without detections.
            self._sync.optional_wall_enabled = bool(self._tracker.tracks)

    def _skip_stale(self, frame: dict[str, Any]) -> bool:
        """True when `frame` (no detections, objects tracked) waited so long that the next one is served
        instead (see StaleFrameGate and the skip_stale_frames parameter)."""
        if self._stale_gate is None or "detections" in frame or not self._tracker.tracks:
            return False
        stamp = _image_stamp(frame)
        with self._lock:
            arrival = self._image_arrival_ns.get(stamp)
            skip = arrival is not None and self._stale_gate.should_skip((time.time_ns() - arrival) / 1e9)
            if skip:
                del self._image_arrival_ns[stamp]
        return skip

    def _convert_inputs(self, frame: dict[str, Any]):
        """Messages -> (rgb, K, boxes or None without detections, depth) or None (the problem reported)."""
        try:
            rgb = image_to_numpy(frame["image"])
        except ValueError as e:
            return self._problem("image", str(e))
        try:
            K, (h, w), self._intrinsics_used = camera_info_intrinsics(frame["camera_info"], self.cfg["intrinsics"])
        except ValueError as e:
            return self._problem("camera_info", str(e))
        if (self._intrinsics_used == "k" and not self._distortion_warned
                and camera_info_has_distortion(frame["camera_info"])):
            # Only with intrinsics:=k: by default a distorted camera's image is taken as rectified (p).
            self._distortion_warned = True
            self.get_logger().warning("camera_info has non-zero distortion but intrinsics:=k: MegaPose expects an "
                                      "undistorted image; subscribe to the rectified stream (image_rect) and leave "
                                      "intrinsics at auto (or p)")
        if rgb.shape[:2] != (h, w):
            return self._problem("size_mismatch", f"image is {rgb.shape[1]}x{rgb.shape[0]} but camera_info is {w}x{h}")
        # No pose, for new or tracked objects, from an image that cannot hold them: the tracks wait.
        problem = image_geometry_problem(K, (h, w))
        if problem:
            return self._problem("frame_geometry", problem)
        depth = None
        if self.cfg["use_depth"]:
            try:
                depth = depth_to_numpy(frame["depth"])
            except ValueError as e:
                return self._problem("depth", str(e))
            if depth.shape != (h, w):
                return self._problem("size_mismatch",
                                     f"depth is {depth.shape[1]}x{depth.shape[0]} but image is {w}x{h}")
            unusable = False
            for problem in depth_problems(frame["depth"], depth, frame["image"].header.frame_id):
                self._problem(problem.kind, problem.text)
                unusable |= problem.unusable
            if unusable:
                return None
        if "detections" not in frame:  # mode track: no detections in time, track the objects we have
            return rgb, K, None, depth
        boxes, rejected = detections_to_boxes_checked(frame["detections"], (h, w))
        for reason in rejected:
            self._problem("detection", reason)
        if self.cfg["label_map_parsed"]:
            boxes = [b._replace(label=map_label(self.cfg["label_map_parsed"], b.label)) for b in boxes]
        if self.cfg["labels"]:
            boxes = [b for b in boxes if b.label in self.cfg["labels"]]
        return rgb, K, boxes, depth

    def _process(self, frame: dict[str, Any]) -> None:
        t0 = time.monotonic()
        start_ns = time.time_ns()
        image_stamp = _image_stamp(frame)
        with self._lock:
            arrival = self._image_arrival_ns.pop(image_stamp, None)
            if arrival is not None:
                self._input_delay_s = (arrival - image_stamp) / 1e9
                self._queue_wait_s = (start_ns - arrival) / 1e9
        inputs = self._convert_inputs(frame)
        if inputs is None:
            return
        rgb, K, boxes, depth = inputs
        try:
            out = self._tracker.step(rgb, K, boxes, depth)
        except Exception as e:
            return self._problem("estimator", f"{type(e).__name__}: {e}")
        for p in out.problems:
            self._problem("label" if p.startswith("unknown label") else "estimate", p)
        self._publish(frame["image"].header, out.objects, rgb, K,
                      held=[t for t in self._tracker.tracks if t.low_score_frames])
        now = self.get_clock().now().nanoseconds
        stamp = frame["image"].header.stamp
        tracked, estimated = "track_s" in out.timings, "estimate_s" in out.timings
        with self._lock:
            self._frames_processed += 1
            self._n_objects = len(out.objects)
            self._waiting = out.waiting
            self._stage = "+".join(n for n, on in (("track", tracked), ("estimate", estimated)) if on) or "idle"
            self._last_frame_stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
            self._steps["track_steps"] += int(tracked)
            self._steps["estimate_steps"] += int(estimated)
            self._steps["frames_without_detections"] += int(boxes is None)
            self._events.update(out.events)
            self._processing_s = time.monotonic() - t0
            self._latency_s = (now - (stamp.sec * 1_000_000_000 + stamp.nanosec)) / 1e9
        self._output_rate.tick()

    def _publish(self, header, tracks, rgb, K, held=()) -> None:
        """Publish this frame's `tracks`. `held`: tracks held for a low score (PoseTracker's
        low_score_frames): no pose, TF or marker, but they keep their instance names and their planning-scene
        objects (at their last confirmed pose), so that one doubtful frame does not take an obstacle away."""
        # Of a symmetric object's equivalent poses, the one nearest the pose published last for its track.
        def as_object(t, TCO):
            return ObjectPose(t.label, TCO, t.score, self._tracker.extents(t.label), t.track_id,
                              self._tracker.box_center(t.label))
        poses = self._symmetric_poses.publishable([(t.track_id, t.label, t.TCO) for t in tracks])
        objects = [as_object(t, TCO) for t, TCO in zip(tracks, poses)]
        named = objects + [as_object(t, t.TCO) for t in held]
        try:
            instances = self._instance_names.names([(o.object_id, o.label) for o in named])
            for obj, instance in zip(objects, instances):
                pose = pose_to_msg(obj.TCO, header)
                self._pub_pose.publish(pose)
                self._instance_pubs.publish(instance, pose)
            self._last_header = header
            if self._pub_collision is not None:
                prefix = self.cfg["tf_prefix"]
                self._publish_collision_ops(self._collision_scene.update(
                    [(prefix + instance, o.label, o.TCO) for o, instance in zip(named, instances)]), header)
            self._pub_det.publish(poses_to_detection3d_array(objects, header))
            markers, self._marker_ids = poses_to_marker_array(objects, header, self._marker_ids, self._mesh_resources)
            self._pub_markers.publish(markers)
            if self.cfg["publish_tf"]:
                names = self._frame_names.names([(o.object_id, o.label) for o in named])[:len(objects)]
                if objects and not header.frame_id:   # tf2 rejects a transform without a parent frame
                    self._problem("tf_frame", "the image has an empty header.frame_id: no TF published (set the "
                                  "camera driver's frame id)")
                elif objects:
                    self._pub_tf.publish(poses_to_tf_message(objects, header, names))
            if self.cfg["publish_overlay"]:
                if self._pub_overlay is None:
                    self._pub_overlay = self.create_publisher(Image, "~/overlay", qos_profile_sensor_data)
                image = draw_overlay(rgb, K, [(o.label, o.TCO, o.extents, o.score) for o in objects])
                self._pub_overlay.publish(numpy_to_image(image, "rgb8", header))
        except Exception as e:  # e.g. a non-rigid pose, or publishing during shutdown
            if not self._stop.is_set():
                self._problem("publish", f"{type(e).__name__}: {e}")

    def _publish_collision_ops(self, ops, header=None) -> None:
        """Publish planning-scene operations [(add|move|remove, id, label, TCO)] (see collision_scene)."""
        if self._pub_collision is None or not ops:
            return
        from msg_adapters.collision_objects import collision_object
        if header is None:   # a removal outside a frame: the frame of the last image, now
            from std_msgs.msg import Header
            header = Header(frame_id=self._last_header.frame_id if self._last_header is not None else "",
                            stamp=self.get_clock().now().to_msg())
        for operation, object_id, label, TCO in ops:
            if operation == "add" and label not in self._collision_meshes:
                continue   # no mesh file for it: not in the planning scene
            self._pub_collision.publish(collision_object(object_id, operation, header, TCO,
                                                         self._collision_meshes.get(label)))

    # ----------------------------------------------------------------- diagnostics
    def diagnostics_status(self) -> dict[str, Any]:
        """The status dict of /diagnostics (see msg_adapters.diagnostics.make_diagnostic_status)."""
        sync = self._sync.stats
        with self._lock:
            recent_error = self._last_error and time.monotonic() - self._last_error_time < 2 * self._throttle.period_s
            values = {
                "state": self._state,
                "lifecycle_state": self.lifecycle_state(),
                "mode": self.cfg["mode"],
                "model": self._model_name,
                "model_requested": self.cfg["model"],
                "model_note": self._model_note,
                "device": self.cfg["device"],
                "intrinsics": self._intrinsics_used or self.cfg["intrinsics"],
                "input_rate_hz": self._image_rate.rate(),
                "output_rate_hz": self._output_rate.rate(),
                "latency_s": self._latency_s,
                "processing_s": self._processing_s,
                "input_delay_s": self._input_delay_s,
                "queue_wait_s": self._queue_wait_s,
                "frames_processed": self._frames_processed,
                "frames_dropped_stale": self._slot.dropped,
                "frames_skipped_stale": self._stale_gate.skipped if self._stale_gate is not None else 0,
                "heap_trims": self._heap_trimmer.trims,
                # Memory that a leak would grow: C heap in use, and Python objects (pymalloc blocks).
                "heap_in_use_mb": round(self._heap_trimmer.heap_in_use_mb(), 2),
                "python_blocks": sys.getallocatedblocks(),
                "messages_dropped_sync": sync.total_dropped(),
                "sets_matched": sync.matched,
                "objects": self._n_objects,
                "objects_waiting_first_estimate": self._waiting,
                "last_stage": self._stage,
                "last_frame_stamp_ns": self._last_frame_stamp_ns,
                "estimate_steps": self._steps["estimate_steps"],
                "track_steps": self._steps["track_steps"],
                "frames_without_detections": self._steps["frames_without_detections"],
                "sets_without_detections": sync.partial,
                "problems": sum(self._problems.values()),
                "last_error": self._last_error,
            }
            values.update({f"messages_received_{s}": n for s, n in sorted(sync.received.items())})
            values.update({f"dropped_sync_{r}": n for r, n in sorted(sync.reasons.items())})
            values.update({f"problems_{k}": n for k, n in sorted(self._problems.items())})
            values.update({f"events_{k}": n for k, n in sorted(self._events.items())})
        if self._state == "failed":
            level, message = "error", f"estimator not available: {self._last_error}"
        elif self._state != "ready":
            level, message = "warn", f"estimator {self._state}"
        elif values["lifecycle_state"] != "active":
            level, message = "ok", f"{values['lifecycle_state']}: inputs not subscribed, {self._n_objects} objects kept"
        elif recent_error:
            level, message = "warn", self._last_error
        elif values["input_rate_hz"] > 0 and values["output_rate_hz"] == 0:
            level, message = "warn", ("images arrive but no frame was processed lately: the stamps of "
                                      + ", ".join(["image"] + [s for s in self._sync.streams[1:]])
                                      + " must agree within sync_tolerance_s")
        else:
            level, message = "ok", f"{values['output_rate_hz']:.1f} Hz, {self._n_objects} objects"
        return {"name": f"{self.get_fully_qualified_name().lstrip('/')}: pose estimation", "hardware_id": str(self.cfg["device"]),
                "level": level, "message": message, "values": values}

    def _publish_diagnostics(self) -> None:
        try:
            self._pub_diag.publish(make_diagnostic_array([self.diagnostics_status()], self.get_clock().now().to_msg()))
        except Exception as e:
            if not self._stop.is_set():
                self._problem("diagnostics", f"{type(e).__name__}: {e}")

    # ----------------------------------------------------------------- shutdown
    def stop(self, timeout_s: float = SHUTDOWN_JOIN_S) -> bool:
        """Ask the worker to stop and wait up to `timeout_s`; True if it ended (a frame in progress may not)."""
        self._stop.set()
        self._slot.close()
        if self._worker is not None:
            self._worker.join(timeout_s)
        try:
            self._publish_collision_ops(self._collision_scene.clear())   # cleanup: nothing left in the scene
        except Exception:   # after SIGINT the context is down: nothing can be published any more
            pass
        return self._worker is None or not self._worker.is_alive()


def _collision_object_type():
    """moveit_msgs/CollisionObject, imported only with publish_collision_objects (the real moveit_msgs, or
    the stand-in built from ros_interfaces/)."""
    from moveit_msgs.msg import CollisionObject
    return CollisionObject


def _image_stamp(frame: dict[str, Any]) -> int | None:
    """Stamp (ns) of the frame's image, None if it has none usable (the sync has reported it)."""
    try:
        return stamp_ns(frame["image"])
    except Exception:
        return None


def run(args: list[str] | None = None) -> int:
    """Create the node and spin until SIGINT/SIGTERM; returns the exit code (0, or 2 for bad parameters)."""
    # rclpy's own handler wakes the executor and shuts the context down, then calls the handler installed
    # before it: for SIGTERM that would be the default one (kill the process at once), so install a no-op
    # first and let spin() end with ExternalShutdownException.
    signal.signal(signal.SIGTERM, lambda signum, frame: None)
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = PoseNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as e:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid parameters: {e}")
        code = 2
    finally:
        if node is not None:
            if not node.stop():
                node.get_logger().warning("the worker is still inside an estimator call: not waiting for it")
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def main(args: list[str] | None = None) -> None:
    """Console entry point: `run`, then leave without the interpreter's finalisation, which takes about 1 s
    once torch is loaded and would wait on nothing useful (a worker still inside an estimator call is
    abandoned): SIGINT/SIGTERM end the process within 2 s."""
    prefer_short_openmp_spin()  # before the worker imports torch (see megapose_core.openmp_env)
    code = run(args)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    main()
