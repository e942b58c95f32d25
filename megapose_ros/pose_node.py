"""ROS 2 node: 6D poses of known meshes from an image, its camera_info and 2D detections (MegaPose).

Subscribes (relative names, remappable): image (sensor_msgs/Image), camera_info (sensor_msgs/CameraInfo),
detections (vision_msgs/Detection2DArray), depth (sensor_msgs/Image, only with use_depth). The streams are
matched by header stamp; a single worker thread processes the newest complete set (older ones are dropped
and counted) and publishes (megapose_ros.pose_outputs), each with the header of the input image, on
node-relative names (the default node name `megapose` without a namespace gives /megapose/poses; in
namespace /cam1, /cam1/megapose/poses), while active (a lifecycle node, see megapose_ros.lifecycle, that
configures and activates itself with autostart, the default). /diagnostics (megapose_ros.node_status) every
second; service ~/reset (std_srvs/Trigger) forgets the tracks. Bad input never stops the node: the frame
is skipped, a throttled warning names the problem and the diagnostics count it. Parameters:
megapose_ros.parameters.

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
from functools import partial
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger
from vision_msgs.msg import Detection2DArray

from megapose_core.openmp_env import prefer_short_openmp_spin
from megapose_ros.flow import HeapTrimmer, LatestSlot, StaleFrameGate
from megapose_ros.frame_inputs import FrameConverter
from megapose_ros.frame_names import node_frame_prefix
from megapose_ros.fastdds_profiles import use_node_profile
from megapose_ros.lifecycle import ManagedPoseNode
from megapose_ros.node_status import NodeStatus
from megapose_ros.parameters import PARAMETERS, STRING_ARRAY, ConfigError, checked_config, live_update_problem
from megapose_ros.pose_outputs import PoseOutputs
from megapose_ros.time_sync import ApproximateTimeSync, stamp_ns
from megapose_ros.tracking import PoseTracker
from msg_adapters.diagnostics import make_diagnostic_array

NODE_NAME = "megapose"
SYNC_POLL_PERIOD_S = 0.003  # how often the wall-clock detections timeout is checked (when on)
IMAGE_QUEUE_DEPTH = 2   # DDS history depth of the image and depth subscriptions (see __init__)
HEAP_TRIM_PERIOD_S = 5.0  # free C-heap pages go back to the system this often (flow.HeapTrimmer)
SHUTDOWN_JOIN_S = 1.0  # the worker gets this long to finish its frame; SIGINT/SIGTERM exit within 2 s
COLLISION_REMOVE_ACK_S = 0.5   # how long MoveIt gets to acknowledge the REMOVE of the collision objects
SIGNAL_POLL_S = 0.1    # the executor returns this often to let a SIGINT/SIGTERM handler run


class PoseNode(ManagedPoseNode):
    """Parameters, subscriptions, stamp sync, one worker thread, publishers, ~/reset and diagnostics; a
    lifecycle node (see megapose_ros.lifecycle) that starts itself with `autostart`."""

    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        for name, p in PARAMETERS.items():
            default = Parameter.Type.STRING_ARRAY if p.default == STRING_ARRAY else p.default
            if name == "tf_prefix":
                default = node_frame_prefix(self.get_namespace(), self.get_name())
            self.declare_parameter(name, default, ParameterDescriptor(
                description=p.description + ("" if p.live else " (read at start: changing it needs a restart)")))
        self.cfg = checked_config({name: self._parameter_value(name) for name in PARAMETERS})
        self.status = NodeStatus(self.cfg["warn_throttle_s"], self.get_logger().warning)
        self.status.model_name = self.cfg["model_choice"].name
        self._converter = FrameConverter(self.cfg, self._problem, self.get_logger().warning)

        # Inputs: sync -> one-slot mailbox -> worker.
        self._search_mode = self.cfg["detections_source"] == "depth"     # no detector: the model searches
        streams = (["image", "camera_info"] + ([] if self._search_mode else ["detections"])
                   + (["depth"] if self.cfg["use_depth"] else []))
        self._detections_optional = (self.cfg["mode"] == "track" and self.cfg["track_without_detections"]
                                     and not self._search_mode)
        wall = self.cfg["detections_wall_timeout_s"]
        self._sync = ApproximateTimeSync(streams, self.cfg["sync_tolerance_s"], self.cfg["sync_queue_size"],
                                         optional=["detections"] if self._detections_optional else [],
                                         optional_timeout_s=self.cfg["detections_timeout_s"],
                                         optional_wall_timeout_s=wall if wall >= 0 and self._detections_optional
                                         else None)
        self._sync.optional_wall_enabled = False   # nothing tracked yet: wait for detections
        self._slot = LatestSlot()
        self._stale_gate = StaleFrameGate() if self.cfg["mode"] == "track" and self.cfg["skip_stale_frames"] else None
        qos = (QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) if self.cfg["reliable_qos"]
               else qos_profile_sensor_data)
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

        self.outputs = PoseOutputs(self, self.cfg, self._problem)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._reset_requested = threading.Event()
        self._srv_reset = self.create_service(Trigger, "~/reset", self._on_reset)
        self._diag_timer = self.create_timer(self.cfg["diagnostics_period_s"], self._publish_diagnostics)

        self._stop = threading.Event()   # of the current worker (started on configure)
        self._loaded = threading.Event()
        self._heap_trimmer = HeapTrimmer(HEAP_TRIM_PERIOD_S)
        self._tracker = None
        self._search = None      # megapose_ros.background_search.BackgroundSearch (detections_source depth)
        self._search_targets: dict[str, int] = {}
        self._worker: threading.Thread | None = None
        if self.cfg["autostart"]:
            self.start_autostart()
        else:
            self.status.state = "unconfigured"
            self.get_logger().info("autostart is off: waiting for the lifecycle transitions configure, activate")
        self.get_logger().info(
            f"mode={self.cfg['mode']} model={self.status.model_name} device={self.cfg['device']} inputs={streams} "
            f"({'reliable' if self.cfg['reliable_qos'] else 'sensor-data'} QoS"
            f"{', detections optional' if self._detections_optional else ''})")

    @property
    def _state(self) -> str:   # read by megapose_ros.lifecycle
        return self.status.state

    def _parameter_value(self, name: str) -> Any:
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:  # declared by type only (labels) and not set
            return None

    def _problem(self, kind: str, text: str, warn: bool = True) -> None:
        self.status.problem(kind, text, warn)

    # ----------------------------------------------------------------- live parameters
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Accept changes of LIVE_PARAMETERS with valid values (applied at the next frame); refuse the rest."""
        for p in params:
            problem = live_update_problem(p.name, p.value)
            if problem:
                return SetParametersResult(successful=False, reason=problem)
        for p in params:
            self.cfg[p.name] = p.value
            tracker = self._tracker
            if tracker is not None and hasattr(tracker, p.name):
                setattr(tracker, p.name, type(getattr(tracker, p.name))(p.value))
            if p.name == "search_period_s" and self._search is not None:
                self._search.period_s = float(p.value)
            self.get_logger().info(f"parameter {p.name} = {p.value!r}")
        return SetParametersResult(successful=True)

    # ----------------------------------------------------------------- callbacks
    def _on_message(self, stream: str, msg: Any) -> None:
        if stream == "image":
            try:
                self.status.image_arrived(stamp_ns(msg))
                if self._stale_gate is not None:
                    self._stale_gate.arrived(time.monotonic())
            except Exception:
                pass   # no stamp: the sync reports it
        try:
            match = self._sync.push(stream, msg)
        except Exception as e:  # e.g. a message without a header stamp
            self._problem("sync", f"{stream}: {type(e).__name__}: {e}")
            return
        self.status.report_unmatched(self._sync.stats, self.cfg["sync_tolerance_s"])
        if match is not None:
            # A frame with detections is not replaced by a newer one without while it waits for the worker.
            self._slot.put(match, priority=int("detections" in match))

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._reset_requested.set()
        response.success = True
        response.message = "tracks are forgotten before the next frame"
        return response

    # ----------------------------------------------------------------- worker
    def _setup_estimator(self) -> None:
        """Runs in the worker thread: creates the estimator (slow: meshes, models) and what depends on it."""
        cfg = self.cfg
        from megapose_core import estimators   # the models import torch: after prefer_short_openmp_spin
        from megapose_core.meshes import find_mesh_files
        labels = None  # all the meshes of the folder
        if cfg["labels"]:
            available = find_mesh_files(cfg["meshes_dir"])
            unknown = [label for label in cfg["labels"] if label not in available]
            if unknown:
                self._problem("config", f"labels {unknown} have no mesh in {cfg['meshes_dir']}")
            labels = [label for label in cfg["labels"] if label in available]
            if not labels:
                raise ConfigError(f"none of the labels {cfg['labels']} has a mesh in {cfg['meshes_dir']}")
        settings = {"so3_grid_size": cfg["so3_grid_size"]}
        if cfg["n_pose_hypotheses"] > 0:
            settings["n_pose_hypotheses"] = cfg["n_pose_hypotheses"]
        est = estimators.create_estimator(
            meshes_dir=cfg["meshes_dir"], mesh_units=cfg["mesh_units"], model=cfg["model"],
            models_dir=cfg["models_dir"], device=cfg["device"], use_depth=cfg["use_depth"], labels=labels,
            dtype=cfg["dtype"], num_threads=cfg["num_threads"] or None, coarse_run_dir=cfg["coarse_run_dir"],
            refiner_run_dir=cfg["refiner_run_dir"], **settings)
        self.status.model_name, self.status.model_note = str(est.model_name), est.model_note
        if est.model_note:
            self.get_logger().warning(f"model:={cfg['model']}: {est.model_note}")
        if est.requires_depth and not cfg["use_depth"]:
            raise ConfigError(f"model {est.model_name!r} needs depth: set use_depth:=true")
        if self._search_mode:
            if not est.can_search:
                raise ConfigError(f"detections_source depth: model {est.model_name!r} cannot find objects without "
                                  "detections (use model:=geometric, or detections_source:=topic with a detector)")
            targets = {label: cfg["max_instances"] for label in est.labels}
            self._search_targets = targets
            from megapose_ros.background_search import BackgroundSearch
            self._search = BackgroundSearch(
                lambda rgb, K, depth, known: est.search(rgb, K, depth, targets, self.cfg["score_threshold"], known),
                cfg["search_period_s"], lambda e: self._problem("search", f"{type(e).__name__}: {e}"))
        self._tracker = PoseTracker(
            est, mode=cfg["mode"], score_threshold=cfg["score_threshold"], lost_after_frames=cfg["lost_after_frames"],
            reinit_iou_threshold=cfg["reinit_iou_threshold"], n_refiner_iterations=cfg["n_refiner_iterations"],
            track_refiner_iterations=cfg["track_refiner_iterations"],
            max_new_objects_per_frame=cfg["max_new_objects_per_frame"], low_score_frames=cfg["low_score_frames"])
        self.outputs.use_meshes(est)

    # ----------------------------------------------------------------- lifecycle hooks (megapose_ros.lifecycle)
    def _subscribe(self) -> None:
        self.outputs.open_scene()
        if not self._subs:
            self._subs = [self.create_subscription(*spec) for spec in self._subscription_specs]

    def _unsubscribe(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []

    def _leave_scene_on_deactivate(self) -> bool:
        """With remove_collision_objects_on_deactivate: REMOVE the planning-scene objects until activate
        (True). By default they stay: the objects are still there while the arm moves."""
        if not self.cfg["remove_collision_objects_on_deactivate"]:
            return False
        self.outputs.remove_collision_objects(COLLISION_REMOVE_ACK_S, close=True)
        return True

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
        self.status.state = "unconfigured"
        return ended

    def _worker_main(self, stop: threading.Event, slot: LatestSlot) -> None:
        self.status.state = "loading"
        try:
            self._setup_estimator()
        except Exception as e:  # the node stays up and reports it
            self.status.state = "failed"
            self._problem("estimator_setup", f"{type(e).__name__}: {e}", warn=False)
            self.get_logger().error(f"estimator setup failed, no poses will be published: {type(e).__name__}: {e}")
            self._loaded.set()
            return
        self.status.state = "ready"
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
                self.outputs.reset()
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
        waited = self.status.waited_s(stamp)
        skip = waited is not None and self._stale_gate.should_skip(waited)
        if skip:
            self.status.forget_arrival(stamp)
        return skip

    def _process(self, frame: dict[str, Any]) -> None:
        t0 = time.monotonic()
        self.status.frame_started(_image_stamp(frame))
        inputs = self._converter.convert(frame)
        if inputs is None:
            return
        try:
            if self._search_mode:
                out = self._search_step(frame, inputs)
            else:
                out = self._tracker.step(inputs.rgb, inputs.K, inputs.boxes, inputs.depth)
        except Exception as e:
            return self._problem("estimator", f"{type(e).__name__}: {e}")
        for p in out.problems:
            self._problem("label" if p.startswith("unknown label") else "estimate", p)
        header = frame["image"].header
        try:
            self.outputs.publish(header, out.objects, inputs.rgb, inputs.K, self._tracker.extents,
                                 self._tracker.box_center, held=[t for t in self._tracker.tracks if t.low_score_frames])
        except Exception as e:  # e.g. a non-rigid pose, or publishing during shutdown
            if not self._stop.is_set():
                self._problem("publish", f"{type(e).__name__}: {e}")
        stamp = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
        self.status.frame_done(out, inputs.boxes is None, stamp, time.monotonic() - t0,
                               self.get_clock().now().nanoseconds)

    def _search_step(self, frame: dict[str, Any], inputs):
        """detections_source depth: mode estimate searches this frame; mode track tracks the objects found and
        offers the frame to the background search, whose finds start tracks (megapose_ros.background_search)."""
        header, tracker = frame["image"].header, self._tracker
        if self.cfg["mode"] == "estimate":
            found = self._tracker.estimator.search(inputs.rgb, inputs.K, inputs.depth, self._search_targets,
                                                   self.cfg["score_threshold"])
            self.outputs.publish_proposals(found.proposals, header)
            return tracker.found_frame(inputs.K, found.poses)
        done = self._search.take()       # found on an earlier frame: tracked on from this one
        started = 0
        if done is not None:
            searched_header, found = done
            self.outputs.publish_proposals(found.proposals, searched_header)
            started = tracker.add_found(inputs.K, found.poses)
        out = tracker.step(inputs.rgb, inputs.K, None, inputs.depth)
        out.events["new_found"] += started
        lost = any(out.events[k] for k in ("lost_no_detection", "lost_low_score", "lost_error"))
        self._search.offer(header, inputs.rgb, inputs.K, inputs.depth, [(t.label, t.TCO) for t in tracker.tracks],
                           len(tracker.tracks), lost)
        return out

    # ----------------------------------------------------------------- diagnostics
    def diagnostics_status(self) -> dict[str, Any]:
        """The status dict of /diagnostics (see megapose_ros.node_status)."""
        status = self.status.status(self.get_fully_qualified_name().lstrip("/"), self.cfg, self.lifecycle_state(),
                                    self._converter.intrinsics_used, self._sync, self._slot, self._stale_gate,
                                    self._heap_trimmer)
        if self._search is not None:
            status["values"].update(search_runs=self._search.runs, search_running=self._search.running,
                                    search_last_s=self._search.last_s)
        status["values"]["detections_source"] = self.cfg["detections_source"]
        return status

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
        if self._search is not None:
            self._search.close()     # a search in progress is not waited for
        if self._worker is not None:
            self._worker.join(timeout_s)
        # Nothing left in MoveIt's scene, acknowledged, and nothing added back by a frame still in progress.
        if not self.outputs.remove_collision_objects(COLLISION_REMOVE_ACK_S, close=True):
            self.get_logger().warning(f"the REMOVE of the collision objects was sent but not acknowledged within "
                                      f"{COLLISION_REMOVE_ACK_S} s by every /collision_object subscriber (a Fast "
                                      f"DDS profile of your own: see docs/grasping.md, 'Stopping')")
        return self._worker is None or not self._worker.is_alive()


def _image_stamp(frame: dict[str, Any]) -> int | None:
    """Stamp (ns) of the frame's image, None if it has none usable (the sync has reported it)."""
    try:
        return stamp_ns(frame["image"])
    except Exception:
        return None


class StopRequest:
    """SIGINT and SIGTERM set it (``signal_name``): the node then stops on its own terms, with its context still
    up. rclpy's own handlers would shut the context down first, after which nothing, not even the REMOVE of
    the collision objects, can be published."""

    def __init__(self):
        self.event = threading.Event()
        self.signal_name = ""

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        self.signal_name = signal.Signals(signum).name
        self.event.set()


def run(args: list[str] | None = None) -> int:
    """Create the node and spin until SIGINT/SIGTERM; returns the exit code (0, or 2 for bad parameters).

    On a signal: the worker stops, the collision objects are removed (and acknowledged, see
    `PoseNode.stop`), then the node, the executor and the context are torn down in that order, so that the
    middleware deletes its participant and its shared-memory segments in /dev/shm: a node restarted all
    day leaves nothing behind. All of it within 2 s."""
    request = StopRequest()
    request.install()
    use_node_profile()   # prompt acknowledgements of the REMOVEs (see megapose_ros.fastdds_profiles)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    context = rclpy.get_default_context()
    executor = SingleThreadedExecutor(context=context)
    node = None
    code = 0
    try:
        node = PoseNode()
        executor.add_node(node)
        while not request.event.is_set() and context.ok():
            executor.spin_once(timeout_sec=SIGNAL_POLL_S)
        if request.signal_name:
            node.get_logger().info(f"{request.signal_name}: stopping")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as e:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"invalid parameters: {e}")
        code = 2
    finally:
        if node is not None:
            if not node.stop():
                node.get_logger().warning("the worker is still inside an estimator call (or loading the model): "
                                          "not waiting for it")
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown(timeout_sec=0.1)
        rclpy.try_shutdown()
        context.destroy()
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
