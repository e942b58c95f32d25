"""Drive a pose node over real ROS topics: start it as its own process, publish frames to it and collect
what it publishes, keyed by the input stamp. Used by `megapose-demo`, `megapose-bench node` and the
integration tests.

- `PoseNodeProcess`: the installed `pose_node` executable (or `python -m megapose_ros.pose_node`) with
  parameters, its log in a file, RSS from /proc, a SIGINT stop that reports the exit code and time.
- `PoseNodeClient`: publishers of image / camera_info / detections (/ depth), subscribers of the node's
  ~/detections, ~/poses (/megapose/... without a namespace), /diagnostics (and ~/overlay), the ~/reset
  client, all in a private rclpy context spun by a background thread.

Every process gets loopback-only discovery and an explicit domain id (`ros_process_env`), and, with Fast
DDS (the default RMW) and no profile of the user's, `fastdds_profiles.LOCAL_TRANSPORT_PROFILE`: shared-memory
transport with 16 MiB segments beside UDP on 127.0.0.1. With the built-in transports, best-effort 640x480 images at 30 Hz
between two processes of this host lose most samples (13-50 of 90 arrived in a test here) and reliable
ones stall for the 3 s heartbeat when a fragment is lost; with it all arrive, in a few ms.
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from megapose_ros.fastdds_profiles import LOCAL_TRANSPORT_PROFILE, use_profile

NS_PER_S = 1_000_000_000
NODE_NAME = "megapose"


def _add_local_transport(env: dict[str, str]) -> None:
    use_profile(env, LOCAL_TRANSPORT_PROFILE)   # not over a profile of the user's


def ros_process_env(domain_id: int | None = None, base: Mapping[str, str] | None = None,
                    local_transport: bool = True) -> dict[str, str]:
    """Environment of a ROS process: loopback discovery only, `domain_id` (default: random 100-199) and,
    with `local_transport`, the shared-memory Fast DDS profile (see the module docstring)."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(random.randint(100, 199) if domain_id is None else int(domain_id))
    env.setdefault("PYTHONUNBUFFERED", "1")
    if local_transport:
        _add_local_transport(env)
    return env


def configure_this_process(local_transport: bool = True) -> None:
    """Loopback-only discovery (and the shared-memory profile) for ROS participants created by this process
    from now on; the domain is given to rclpy.init. A profile of the user's is kept."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if local_transport:
        env = dict(os.environ)
        _add_local_transport(env)
        if "FASTRTPS_DEFAULT_PROFILES_FILE" in env:
            os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = env["FASTRTPS_DEFAULT_PROFILES_FILE"]


def installed_pose_node() -> str | None:
    """Path of the colcon-installed `pose_node` executable (lib/megapose_ros/pose_node of the package
    prefix in AMENT_PREFIX_PATH), or None."""
    try:
        from ament_index_python.packages import get_package_prefix
        prefix = get_package_prefix("megapose_ros")
    except (ImportError, LookupError, ValueError, OSError):  # PackageNotFoundError is a KeyError; OSError:
        return None                                          # AMENT_PREFIX_PATH not set
    exe = Path(prefix) / "lib" / "megapose_ros" / "pose_node"
    return str(exe) if os.access(exe, os.X_OK) else None


def environment_problem() -> str | None:
    """One line saying what to source when this process lacks the package's ROS environment (the
    installed pose node or the vision_msgs messages not found, e.g. in a new shell), else None."""
    missing = []
    if installed_pose_node() is None:
        missing.append("the installed pose_node (AMENT_PREFIX_PATH)")
    try:
        import vision_msgs.msg  # noqa: F401
    except ImportError:
        missing.append("vision_msgs")
    if not missing:
        return None
    env_sh = Path(__file__).resolve().parents[1] / "scripts" / "env.sh"
    where = (f"source {env_sh}" if env_sh.is_file()
             else "source your ROS workspace (source /opt/ros/jazzy/setup.bash && source install/setup.bash)")
    return f"{' and '.join(missing)} not found: the ROS environment is not set; run `{where}` first"


def param_text(value: Any) -> str:
    """A parameter value as `-p name:=value` wants it (YAML): bools lower case, lists as [a, b]."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(param_text(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def pose_node_command(params: Mapping[str, Any], executable: str | Sequence[str] | None = None,
                      namespace: str = "") -> list[str]:
    """argv of the pose node with `params` (None values are left out), in `namespace` (e.g. "/cam1"; ""
    for none). `executable`: a path or argv prefix; default the installed executable, else
    `python -m megapose_ros.pose_node`."""
    if executable is None:
        exe = installed_pose_node()
        cmd = [exe] if exe else [sys.executable, "-m", "megapose_ros.pose_node"]
    else:
        cmd = [executable] if isinstance(executable, (str, os.PathLike)) else list(executable)
    cmd = [str(c) for c in cmd] + ["--ros-args"]
    if namespace:
        cmd += ["-r", f"__ns:=/{namespace.strip('/')}"]
    for name, value in params.items():
        if value is not None:
            cmd += ["-p", f"{name}:={param_text(value)}"]
    return cmd


class PoseNodeProcess:
    """The pose node as a child process; stdout and stderr go to `log_path` (a temporary file by default).
    `command`: an argv of its own (e.g. the one a launch file builds) instead of `pose_node_command`'s."""

    def __init__(self, params: Mapping[str, Any], env: Mapping[str, str], executable=None,
                 log_path: str | Path | None = None, cwd: str | Path | None = None, namespace: str = "",
                 command: Sequence[str] | None = None):
        self.command = list(command) if command is not None else pose_node_command(params, executable, namespace)
        if log_path is None:
            fd, log_path = tempfile.mkstemp(prefix="megapose_node_", suffix=".log")
            os.close(fd)
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(self.command, env=dict(env), cwd=cwd, stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.pid = self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def memory_mb(self) -> dict[str, float]:
        """Resident memory of the node process in MiB from /proc/<pid>/status: "rss" (VmRSS) and its parts
        "anon" (heap, stacks), "file" (mapped files: libraries, models) and "shmem" (shared memory, e.g. the
        Fast DDS shared-memory segments); NaN once it ended."""
        keys = {"VmRSS:": "rss", "RssAnon:": "anon", "RssFile:": "file", "RssShmem:": "shmem"}
        out = dict.fromkeys(keys.values(), float("nan"))
        try:
            for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                name = line.split(maxsplit=1)[0] if line else ""
                if name in keys:
                    out[keys[name]] = int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return out

    def rss_mb(self) -> float:
        """Resident memory of the node process (VmRSS) in MiB; NaN once it ended."""
        return self.memory_mb()["rss"]

    def log_text(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> tuple[int | None, float]:
        """Send `sig`, wait up to `timeout_s`; returns (exit code, seconds it took). Kills it if it hangs
        (exit code then as the kill gives it)."""
        t0 = time.monotonic()
        if self.alive():
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        elapsed = time.monotonic() - t0
        self._log.close()
        return self.proc.returncode, elapsed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.alive():
            self.proc.kill()
            self.proc.wait(5)
        if not self._log.closed:
            self._log.close()


@dataclass
class FrameResult:
    """What the node published for one input stamp: the Detection3DArray (labels, scores, poses), the
    PoseStamped messages, and when the Detection3DArray arrived (time.time_ns and time.monotonic)."""
    stamp_ns: int
    detections: Any = None
    poses: list = field(default_factory=list)
    received_ns: int = 0
    received_monotonic: float = 0.0
    proposals: Any = None        # the Detection2DArray of ~/proposals (detections_source depth)

    @property
    def objects(self) -> list[dict]:
        """[{label, id, score, TCO [4, 4]}] from the Detection3DArray."""
        from msg_adapters.poses import pose_msg_to_matrix
        out = []
        for d in (self.detections.detections if self.detections is not None else []):
            hyp = d.results[0]
            out.append({"label": hyp.hypothesis.class_id, "id": d.id, "score": float(hyp.hypothesis.score),
                        "TCO": pose_msg_to_matrix(hyp.pose.pose)})
        return out


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def make_header(stamp_ns: int, frame_id: str):
    from std_msgs.msg import Header
    h = Header(frame_id=frame_id)
    h.stamp.sec, h.stamp.nanosec = divmod(int(stamp_ns), NS_PER_S)
    return h


def frame_messages(stamp_ns: int, rgb: np.ndarray, K: np.ndarray, boxes: Sequence | None = None,
                   depth: np.ndarray | None = None, frame_id: str = "camera") -> dict[str, Any]:
    """The input messages of one frame, all with the same header: image (rgb8), camera_info (K, the image
    size, no distortion), detections (from boxes [(label, (x1, y1, x2, y2), score)], left out when None)
    and depth (32FC1 metres, when given). Tamper with them freely before `PoseNodeClient.publish`."""
    from sensor_msgs.msg import CameraInfo

    from msg_adapters.detections import boxes_to_detections
    from msg_adapters.image import numpy_to_image
    h = make_header(stamp_ns, frame_id)
    msgs: dict[str, Any] = {"image": numpy_to_image(np.asarray(rgb, np.uint8), "rgb8", h)}
    info = CameraInfo(header=h, height=int(rgb.shape[0]), width=int(rgb.shape[1]), distortion_model="plumb_bob")
    info.k = [float(v) for v in np.asarray(K, dtype=np.float64).reshape(9)]
    info.d = [0.0] * 5
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = np.zeros((3, 4))
    P[:, :3] = np.asarray(K, dtype=np.float64).reshape(3, 3)
    info.p = [float(v) for v in P.reshape(12)]
    msgs["camera_info"] = info
    if boxes is not None:
        msgs["detections"] = boxes_to_detections(boxes, h)
    if depth is not None:
        msgs["depth"] = numpy_to_image(np.asarray(depth, np.float32), "32FC1", h)
    return msgs


class PoseNodeClient:
    """Publishes frames to a pose node and collects its outputs (see the module docstring).

    Args:
        domain_id: the ROS domain of the node (loopback discovery is forced in this process's environment).
        reliable: publish with reliable QoS (the node then needs reliable_qos:=true); else best effort.
        use_depth: also publish depth. overlay: also subscribe to the node's ~/overlay.
        detections: publish detections (False for a node with detections_source depth, which has no such
            input); the node's ~/proposals are collected either way.
        namespace: of this client's node and of the pose node (its inputs and outputs are then
            /<namespace>/image, ..., /<namespace>/megapose/poses, ...; "" for none).
        local_transport: use the shared-memory Fast DDS profile (`configure_this_process`); it only takes
            effect if this process has not created a ROS participant before.
    """

    PUBLISH_ORDER = ("detections", "camera_info", "depth", "image")

    def __init__(self, domain_id: int, reliable: bool = True, use_depth: bool = False, overlay: bool = False,
                 name: str = "megapose_client", namespace: str = "", local_transport: bool = True,
                 detections: bool = True):
        configure_this_process(local_transport)
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, Image
        from std_srvs.srv import Trigger
        from vision_msgs.msg import Detection2DArray, Detection3DArray

        self._rclpy = rclpy
        self._cond = threading.Condition()
        self.frames: dict[int, FrameResult] = {}
        self.overlays: dict[int, Any] = {}
        self.diagnostics: dict[str, str] = {}
        self.diagnostics_level = -1
        self.diagnostics_message = ""
        self.n_diagnostics = 0
        # Fully qualified name of the pose node: /megapose, or /<namespace>/megapose.
        self.pose_node_name = "/" + "/".join(p for p in (namespace.strip("/"), NODE_NAME) if p)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(domain_id))
        try:
            self.node = rclpy.create_node(name, namespace=namespace or None, context=self.context)
            qos = (QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) if reliable
                   else qos_profile_sensor_data)
            types = {"image": Image, "camera_info": CameraInfo, "detections": Detection2DArray, "depth": Image}
            streams = ["image", "camera_info"] + (["detections"] if detections else []) + (["depth"] if use_depth else [])
            self.publishers = {s: self.node.create_publisher(types[s], s, qos) for s in streams}
            target = self.pose_node_name
            self.node.create_subscription(Detection3DArray, f"{target}/detections", self._on_det3d, 100)
            self.node.create_subscription(PoseStamped, f"{target}/poses", self._on_pose, 200)
            self.node.create_subscription(Detection2DArray, f"{target}/proposals", self._on_proposals, 10)
            self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
            if overlay:
                self.node.create_subscription(Image, f"{target}/overlay", self._on_overlay, qos_profile_sensor_data)
            self._reset = self.node.create_client(Trigger, f"{target}/reset")
            self._trigger = Trigger
            self._executor = SingleThreadedExecutor(context=self.context)
            self._executor.add_node(self.node)
        except Exception:
            rclpy.try_shutdown(context=self.context)
            raise
        self._thread = threading.Thread(target=self._spin, name="megapose_client_spin", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ callbacks (spin thread)
    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # ExternalShutdownException, or the context shut down under us at close()
            pass

    def _frame(self, stamp) -> FrameResult:
        t = stamp_to_ns(stamp)
        if t not in self.frames:
            self.frames[t] = FrameResult(t)
        return self.frames[t]

    def _on_det3d(self, msg) -> None:
        with self._cond:
            f = self._frame(msg.header.stamp)
            f.detections, f.received_ns, f.received_monotonic = msg, time.time_ns(), time.monotonic()
            self._cond.notify_all()

    def _on_pose(self, msg) -> None:
        with self._cond:
            self._frame(msg.header.stamp).poses.append(msg)
            self._cond.notify_all()

    def _on_proposals(self, msg) -> None:
        with self._cond:
            self._frame(msg.header.stamp).proposals = msg
            self._cond.notify_all()

    def _on_overlay(self, msg) -> None:
        with self._cond:
            self.overlays[stamp_to_ns(msg.header.stamp)] = msg
            self._cond.notify_all()

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith(f"{self.pose_node_name.lstrip('/')}:"):
                with self._cond:
                    self.diagnostics = {kv.key: kv.value for kv in status.values}
                    self.diagnostics_level = int.from_bytes(status.level, "little")
                    self.diagnostics_message = status.message
                    self.n_diagnostics += 1
                    self._cond.notify_all()

    # ------------------------------------------------------------ waiting
    def wait_for(self, predicate: Callable[[], Any], timeout_s: float) -> Any:
        """Wait until predicate() (called under the client's lock) is truthy; returns its value, or None on
        timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))

    def wait_ready(self, timeout_s: float = 60.0) -> str | None:
        """Wait until the node reports state ready or failed and every publisher has a subscriber; returns
        the state (None on timeout)."""
        def ready():
            state = self.diagnostics.get("state")
            matched = all(p.get_subscription_count() > 0 for p in self.publishers.values())
            return state if state in ("ready", "failed") and (matched or state == "failed") else None
        return self.wait_for(ready, timeout_s)

    def wait_diagnostics(self, predicate: Callable[[dict], bool], timeout_s: float = 10.0) -> dict | None:
        """Wait for a diagnostics message whose values satisfy predicate(values); returns a copy."""
        return self.wait_for(lambda: dict(self.diagnostics) if self.diagnostics and predicate(self.diagnostics)
                             else None, timeout_s)

    def wait_frame(self, stamp_ns: int, timeout_s: float = 30.0, settle_s: float = 0.5) -> FrameResult | None:
        """Wait for the node's Detection3DArray of `stamp_ns`, then up to `settle_s` more for one PoseStamped
        per detection (the topics are not ordered with each other). None on timeout."""
        f = self.wait_for(lambda: self.frames.get(stamp_ns) if stamp_ns in self.frames and
                          self.frames[stamp_ns].detections is not None else None, timeout_s)
        if f is None:
            return None
        self.wait_for(lambda: len(f.poses) >= len(f.detections.detections), settle_s)
        return f

    # ------------------------------------------------------------ acting
    def publish(self, msgs: Mapping[str, Any], order: Sequence[str] = PUBLISH_ORDER) -> None:
        """Publish the messages of one frame (stream -> message), detections first and the image last."""
        for name in order:
            if name in msgs and name in self.publishers:
                self.publishers[name].publish(msgs[name])

    def publish_frame(self, stamp_ns: int, rgb: np.ndarray, K: np.ndarray, boxes: Sequence | None = None,
                      depth: np.ndarray | None = None, frame_id: str = "camera") -> dict[str, Any]:
        """Build (see `frame_messages`) and publish one frame; returns its messages."""
        msgs = frame_messages(stamp_ns, rgb, K, boxes, depth, frame_id)
        self.publish(msgs)
        return msgs

    def reset(self, timeout_s: float = 10.0) -> bool:
        """Call the node's ~/reset; True when the node answered with success."""
        if not self._reset.wait_for_service(timeout_sec=timeout_s):
            return False
        future = self._reset.call_async(self._trigger.Request())
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout_s):
            return False
        result = future.result()
        return bool(result is not None and result.success)

    def close(self) -> None:
        try:
            self._executor.shutdown(timeout_sec=1.0)
        except Exception:
            pass
        try:
            self.node.destroy_node()
        except Exception:
            pass
        self._rclpy.try_shutdown(context=self.context)
        self._thread.join(2.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def restamp(msgs: dict, stamp_ns: int) -> None:
    """Set the header stamp of every message of a frame (``frame_messages``), detections included."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    headers = [m.header for m in msgs.values()]
    if "detections" in msgs:
        headers += [d.header for d in msgs["detections"].detections]
    for h in headers:
        h.stamp.sec, h.stamp.nanosec = sec, nanosec
