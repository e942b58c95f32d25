"""Everything the pose node publishes about the objects of a frame: ~/poses, the per-instance topics,
~/detections, ~/markers, /tf, ~/overlay, MoveIt's /collision_object and (no detector) ~/proposals; with the names that stay with a
track (TF children, instance topics, collision ids), the symmetric-pose filter, and what the meshes give
them (marker meshes, collision meshes, symmetries), taken once from the estimator's mesh database."""
from __future__ import annotations

import threading
from typing import Any, Callable

from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import Detection2DArray, Detection3DArray
from visualization_msgs.msg import MarkerArray

from megapose_core.object_symmetries import SymmetricPoseFilter, load_symmetries
from megapose_ros.collision_scene import CollisionScene
from megapose_ros.frame_names import InstanceFrameNames
from megapose_ros.instance_topics import InstancePublishers
from megapose_ros.overlay import draw_overlay
from megapose_ros.parameters import COLLISION_MESH_MAX_FACES
from msg_adapters.detections import boxes_to_detections
from msg_adapters.image import numpy_to_image
from msg_adapters.markers import MeshResource, poses_to_marker_array
from msg_adapters.poses import ObjectPose, pose_to_msg, poses_to_detection3d_array
from msg_adapters.tf import poses_to_tf_message

RELIABLE_100 = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)   # as tf2_ros' broadcaster


class PoseOutputs:
    """The publishers of one node (module docstring).

    Args:
        node: the rclpy node (publishers, clock).
        cfg: its configuration (``tf_prefix``, ``publish_tf``, ``publish_overlay``, ``publish_collision_objects``).
        problem: reports a problem (kind, text).
    """

    def __init__(self, node, cfg: dict, problem: Callable[[str, str], None]):
        self.node, self.cfg, self.problem = node, cfg, problem
        self.pub_pose = node.create_publisher(PoseStamped, "~/poses", 10)
        self.pub_det = node.create_publisher(Detection3DArray, "~/detections", 10)
        self.pub_markers = node.create_publisher(MarkerArray, "~/markers", 10)
        self.pub_tf = node.create_publisher(TFMessage, "/tf", RELIABLE_100)
        self.pub_overlay = None   # created when publish_overlay is (or becomes) true
        self.pub_proposals = (node.create_publisher(Detection2DArray, "~/proposals", 10)
                              if cfg["detections_source"] == "depth" else None)
        self.pub_collision = None
        if cfg["publish_collision_objects"]:
            from moveit_msgs.msg import CollisionObject   # the real moveit_msgs, or the stand-in of ros_interfaces/
            self.pub_collision = node.create_publisher(CollisionObject, "/collision_object", RELIABLE_100)
        self.frame_names = InstanceFrameNames(cfg["tf_prefix"])
        self.instance_names = InstanceFrameNames("")   # ~/objects/<label>[_n]/pose (instance_topics)
        self.instance_pubs = InstancePublishers(lambda topic: node.create_publisher(PoseStamped, topic, 10))
        self.collision_scene = CollisionScene()
        self._scene_lock = threading.Lock()   # the worker publishes frames, lifecycle and shutdown remove
        self._scene_open = True               # False: no object is added until open_scene()
        self.symmetric_poses = SymmetricPoseFilter({})
        self.mesh_resources: dict = {}     # label -> MeshResource (RViz markers; cubes without one)
        self.collision_meshes: dict = {}   # label -> shape_msgs/Mesh
        self.marker_ids: set[int] = set()
        self.last_header = None

    def use_meshes(self, estimator) -> None:
        """Marker meshes, collision meshes (decimated) and symmetries of the estimator's objects, from its mesh
        database (the meshes are loaded once, by the estimator)."""
        from megapose_core.meshes import UNIT_SCALES, simplified_mesh   # torch: loaded with the estimator
        scale = UNIT_SCALES[self.cfg["mesh_units"]]
        labels = list(estimator.labels)
        meshes = {label: estimator.mesh_db[label] for label in labels if label in estimator.mesh_db}
        self.mesh_resources = {label: MeshResource(m.path.resolve().as_uri(), scale)
                               for label, m in meshes.items() if m.path is not None}
        if self.pub_collision is not None:
            from msg_adapters.collision_objects import mesh_to_shape_msg
            self.collision_meshes = {}
            for label, mesh in meshes.items():
                small = simplified_mesh(mesh, COLLISION_MESH_MAX_FACES)
                self.collision_meshes[label] = mesh_to_shape_msg(small.vertices, small.faces)
        try:
            symmetries = load_symmetries(self.cfg["meshes_dir"], labels, scale)
        except ValueError as e:
            self.problem("config", f"symmetries not used: {e}")
            symmetries = {}
        if symmetries:
            self.node.get_logger().info(f"symmetric labels (published poses do not flip): {sorted(symmetries)}")
        self.symmetric_poses = SymmetricPoseFilter(symmetries)

    def reset(self) -> None:
        """Forget the names and the symmetric-pose history; REMOVE every collision object."""
        self.frame_names.reset()
        self.instance_names.reset()
        self.symmetric_poses.reset()
        with self._scene_lock:
            self.publish_collision_ops(self.collision_scene.clear())

    def remove_collision_objects(self, wait_s: float = 0.0, close: bool = False) -> bool:
        """REMOVE every object this node put in the planning scene; with ``close``, add none until
        :meth:`open_scene` (a frame still being processed cannot put one back). ``wait_s`` > 0: wait up to that
        long for every subscriber (MoveIt) to acknowledge them (a reliable publisher); returns False if one
        did not in time (or the middleware is already down), True otherwise."""
        with self._scene_lock:
            self._scene_open = not close
            ops = self.collision_scene.clear()
            if self.pub_collision is None or not ops:
                return True
            try:
                self.publish_collision_ops(ops)
                if wait_s <= 0:
                    return True
                from rclpy.duration import Duration
                return self.pub_collision.wait_for_all_acked(Duration(nanoseconds=int(wait_s * 1e9)))
            except Exception:   # the context is already down: nothing can be published any more
                return False

    def open_scene(self) -> None:
        """Tracked objects go to the planning scene again (they are added on the next frame)."""
        with self._scene_lock:
            self._scene_open = True

    def publish(self, header, tracks, rgb, K, extents: Callable[[str], Any], box_center: Callable[[str], Any],
                held=()) -> None:
        """Publish this frame's ``tracks``. ``held``: tracks held for a low score (PoseTracker's
        low_score_frames): no pose, TF or marker, but they keep their instance names and their planning-scene
        objects (at their last confirmed pose), so that one doubtful frame does not take an obstacle away."""
        def as_object(t, TCO):
            return ObjectPose(t.label, TCO, t.score, extents(t.label), t.track_id, box_center(t.label))
        # Of a symmetric object's equivalent poses, the one nearest the pose published last for its track.
        poses = self.symmetric_poses.publishable([(t.track_id, t.label, t.TCO) for t in tracks])
        objects = [as_object(t, TCO) for t, TCO in zip(tracks, poses)]
        named = objects + [as_object(t, t.TCO) for t in held]
        instances = self.instance_names.names([(o.object_id, o.label) for o in named])
        for obj, instance in zip(objects, instances):
            pose = pose_to_msg(obj.TCO, header)
            self.pub_pose.publish(pose)
            self.instance_pubs.publish(instance, pose)
        self.last_header = header
        if self.pub_collision is not None:
            prefix = self.cfg["tf_prefix"]
            with self._scene_lock:
                if self._scene_open:
                    self.publish_collision_ops(self.collision_scene.update(
                        [(prefix + instance, o.label, o.TCO) for o, instance in zip(named, instances)]), header)
        self.pub_det.publish(poses_to_detection3d_array(objects, header))
        markers, self.marker_ids = poses_to_marker_array(objects, header, self.marker_ids, self.mesh_resources)
        self.pub_markers.publish(markers)
        if self.cfg["publish_tf"]:
            names = self.frame_names.names([(o.object_id, o.label) for o in named])[:len(objects)]
            if objects and not header.frame_id:   # tf2 rejects a transform without a parent frame
                self.problem("tf_frame", "the image has an empty header.frame_id: no TF published (set the camera "
                             "driver's frame id)")
            elif objects:
                self.pub_tf.publish(poses_to_tf_message(objects, header, names))
        if self.cfg["publish_overlay"]:
            if self.pub_overlay is None:
                self.pub_overlay = self.node.create_publisher(Image, "~/overlay", qos_profile_sensor_data)
            image = draw_overlay(rgb, K, [(o.label, o.TCO, o.extents, o.score) for o in objects])
            self.pub_overlay.publish(numpy_to_image(image, "rgb8", header))

    def publish_proposals(self, proposals, header) -> None:
        """~/proposals: what an object search tried (box, label, score), with the header of the frame searched."""
        if self.pub_proposals is not None:
            self.pub_proposals.publish(boxes_to_detections([(p.label, p.box, p.score) for p in proposals], header))

    def publish_collision_ops(self, ops, header=None) -> None:
        """Publish planning-scene operations [(add|move|remove, id, label, TCO)] (see collision_scene)."""
        if self.pub_collision is None or not ops:
            return
        from msg_adapters.collision_objects import collision_object
        if header is None:   # a removal outside a frame: the frame of the last image, now
            from std_msgs.msg import Header
            header = Header(frame_id=self.last_header.frame_id if self.last_header is not None else "",
                            stamp=self.node.get_clock().now().to_msg())
        for operation, object_id, label, TCO in ops:
            if operation == "add" and label not in self.collision_meshes:
                continue   # no mesh file for it: not in the planning scene
            self.pub_collision.publish(collision_object(object_id, operation, header, TCO,
                                                        self.collision_meshes.get(label)))
