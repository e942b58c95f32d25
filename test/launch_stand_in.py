"""The launch file without the launch packages (launch and launch_ros are not installable here): stand-ins
for the few launch / launch_ros classes it uses, which record how they were called, so that a test can read
the arguments it declares, the Node action it returns for given argument values, and the command line
launch_ros would run for that action (`node_command`)."""
from __future__ import annotations

import sys
import types
from pathlib import Path

import yaml

from ros_helpers import REPO

LAUNCH_FILE = REPO / "launch" / "pose_node.launch.py"
INSTALL = REPO / "install" / "megapose_ros"
NODE_EXE = INSTALL / "lib" / "megapose_ros" / "pose_node"
SHARE = INSTALL / "share" / "megapose_ros"


class Recorder:
    """Any launch class: remembers its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration:
    """launch.substitutions.LaunchConfiguration: `perform` answers from `values` (argument -> string)."""
    values: dict = {}

    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return self.values[self.name]


def stand_in_modules() -> dict[str, types.ModuleType]:
    """Module name -> stand-in module, for sys.modules (monkeypatch.setitem)."""
    launch = types.ModuleType("launch")
    launch.LaunchDescription = Recorder
    actions = types.ModuleType("launch.actions")
    actions.DeclareLaunchArgument = Recorder
    actions.OpaqueFunction = Recorder
    subs = types.ModuleType("launch.substitutions")
    subs.LaunchConfiguration = LaunchConfiguration
    subs.PathJoinSubstitution = Recorder
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = Recorder
    ros_subs = types.ModuleType("launch_ros.substitutions")
    ros_subs.FindPackageShare = Recorder
    return {"launch": launch, "launch.actions": actions, "launch.substitutions": subs, "launch_ros": launch_ros,
            "launch_ros.actions": ros_actions, "launch_ros.substitutions": ros_subs}


class LaunchFile:
    """The launch file evaluated with the stand-ins (installed into sys.modules through `monkeypatch`).

    Attributes: namespace (the launch file's globals), entities (of its LaunchDescription), declared
    (argument -> default value)."""

    def __init__(self, monkeypatch, path: Path = LAUNCH_FILE):
        for name, module in stand_in_modules().items():
            monkeypatch.setitem(sys.modules, name, module)
        self.namespace: dict = {}
        exec(compile(path.read_text(), str(path), "exec"), self.namespace)
        self.entities = self.namespace["generate_launch_description"]().args[0]
        self.declared = {e.args[0]: e.kwargs.get("default_value") for e in self.entities
                         if e.args and isinstance(e.args[0], str)}

    def node(self, **arguments: str) -> Recorder:
        """The Node action for these argument values (the others empty, as their defaults are, but
        params_file: the installed config/pose_node.yaml, the default's FindPackageShare resolved)."""
        LaunchConfiguration.values = {**{k: "" for k in self.declared},
                                      "params_file": str(SHARE / "config" / "pose_node.yaml"), "log_level": "info",
                                      "respawn": "false", "respawn_delay": "1.0"}
        LaunchConfiguration.values.update({k: v for k, v in self.declared.items() if isinstance(v, str) and v})
        LaunchConfiguration.values.update(arguments)
        (opaque,) = [e for e in self.entities if e.kwargs.get("function")]
        (node,) = opaque.kwargs["function"](None)
        return node


def node_command(node: Recorder, tmp_path: Path) -> list[str]:
    """The command line launch_ros runs for a Node action: the package's installed executable, the action's
    arguments, then a --ros-args section with the node name and namespace, each parameters entry (a file as
    it is, a dict written to a parameters file of its own) and the remappings."""
    assert node.kwargs["package"] == "megapose_ros" and node.kwargs["executable"] == "pose_node"
    cmd = [str(NODE_EXE), *node.kwargs.get("arguments", []), "--ros-args", "-r", f"__node:={node.kwargs['name']}"]
    if node.kwargs.get("namespace"):
        cmd += ["-r", f"__ns:=/{node.kwargs['namespace'].strip('/')}"]
    for i, entry in enumerate(node.kwargs.get("parameters", [])):
        if isinstance(entry, dict):
            path = tmp_path / f"launch_params_{i}.yaml"
            path.write_text(yaml.safe_dump({"/**": {"ros__parameters": entry}}))
            entry = path
        cmd += ["--params-file", str(entry)]
    for source, target in node.kwargs.get("remappings", []):
        cmd += ["-r", f"{source}:={target}"]
    return cmd
