"""Launch the megapose pose node with a YAML of parameters and the camera / detector topics remapped.

    ros2 launch megapose_ros pose_node.launch.py meshes_dir:=/path/to/meshes \
        image:=/camera/camera/color/image_raw camera_info:=/camera/camera/color/camera_info \
        depth:=/camera/camera/aligned_depth_to_color/image_raw detections:=/detector/detections \
        model:=geometric use_depth:=true

(the topics above are a RealSense's with depth aligned to colour). For a grasp stack add e.g.
`publish_collision_objects:=true label_map:=/path/to/labels.yaml` (and `autostart:=false` to have a
lifecycle manager configure and activate the node). Arguments left empty keep the value of
the params file (default: the installed config/pose_node.yaml, every parameter with its default).
namespace:=cam1 (or an enclosing PushRosNamespace) moves the node and everything it publishes but /tf and
/diagnostics: /cam1/megapose/poses, ..., its inputs /cam1/image, ... unless remapped to absolute names,
and its TF frames cam1/megapose/<label>. use_sim_time:=true for a bag played with --clock; log_level:=debug.
respawn:=true starts the node again whenever it exits (after respawn_delay, 1.0 s): each clean stop (SIGINT,
SIGTERM) removes its collision objects and leaves no shared memory behind; a crash (SIGKILL) cannot.
Written to the ROS 2 Jazzy launch / launch_ros API.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

# Input topics of the node (relative names it subscribes to) -> what they are remapped to by default.
TOPICS = {
    "image": "image",
    "camera_info": "camera_info",
    "depth": "depth",
    "detections": "detections",
}
# Node parameters settable from the command line; empty = keep the params file's value.
PARAMETER_ARGUMENTS = {
    "model": "Model: default | geometric | random | an official megapose-1.0-* name.",
    "models_dir": "Folder of the official megapose-models run folders.",
    "meshes_dir": "Folder of object meshes (<label>.ply or <label>/<mesh>).",
    "device": "Torch device: cpu | cuda | cuda:N.",
    "use_depth": "true: also subscribe to depth (needed by model geometric).",
    "detections_source": "topic (a detector on `detections`) | depth (no detector: the node finds the objects).",
    "mode": "estimate | track.",
    # A file path here: launch_ros may read an inline map given as an argument as YAML (untested here, no
    # launch_ros on PyPI); an inline map belongs in params_file.
    "label_map": "Path of a YAML file mapping detector class ids to mesh labels (one 'id: label' per line).",
    "publish_collision_objects": "true: publish the objects to MoveIt's planning scene on /collision_object.",
    "autostart": "false: start as an unconfigured managed node and wait for lifecycle transitions.",
}
BOOLEAN_PARAMETERS = ("use_depth", "publish_collision_objects", "autostart", "use_sim_time")
# Node arguments that are not parameters of the pose node itself: name -> (default, description).
NODE_ARGUMENTS = {
    "namespace": ("", "Namespace of the node (its outputs become /<namespace>/megapose/...)."),
    "use_sim_time": ("", "true: stamp with the /clock time (a bag played with --clock); empty = params file."),
    "log_level": ("info", "Log level of the node: debug | info | warn | error."),
    "respawn": ("false", "true: start the node again whenever it exits (a crash, a lifecycle manager's shutdown)."),
    "respawn_delay": ("1.0", "Seconds to wait before starting it again (with respawn)."),
}


def _node(context):
    overrides = {}
    for name in (*PARAMETER_ARGUMENTS, "use_sim_time"):
        value = LaunchConfiguration(name).perform(context)
        if value != "":
            overrides[name] = value.lower() == "true" if name in BOOLEAN_PARAMETERS else value
    remappings = [(topic, LaunchConfiguration(topic).perform(context)) for topic in TOPICS]
    return [Node(package="megapose_ros", executable="pose_node", name="megapose", output="screen",
                 namespace=LaunchConfiguration("namespace").perform(context),
                 respawn=LaunchConfiguration("respawn").perform(context).lower() == "true",
                 respawn_delay=float(LaunchConfiguration("respawn_delay").perform(context)),
                 parameters=[LaunchConfiguration("params_file").perform(context), overrides],
                 remappings=remappings,
                 arguments=["--ros-args", "--log-level", LaunchConfiguration("log_level").perform(context)])]


def generate_launch_description() -> LaunchDescription:
    arguments = [DeclareLaunchArgument(
        "params_file",
        default_value=PathJoinSubstitution([FindPackageShare("megapose_ros"), "config", "pose_node.yaml"]),
        description="YAML file of node parameters.")]
    arguments += [DeclareLaunchArgument(topic, default_value=default, description=f"Topic remapped to the node's '{topic}' input.")
                  for topic, default in TOPICS.items()]
    arguments += [DeclareLaunchArgument(name, default_value="", description=description)
                  for name, description in PARAMETER_ARGUMENTS.items()]
    arguments += [DeclareLaunchArgument(name, default_value=default, description=description)
                  for name, (default, description) in NODE_ARGUMENTS.items()]
    return LaunchDescription(arguments + [OpaqueFunction(function=_node)])
