"""Write config/pose_node.yaml from the node's parameter table (every parameter, its default, its
description as a comment). Run after changing PARAMETERS in megapose_ros/parameters.py; a test checks that
the file and the table agree."""
import textwrap
from pathlib import Path

from megapose_ros.parameters import LIVE_PARAMETERS, NAMESPACED_DEFAULTS, PARAMETERS, STRING_ARRAY

OUT = Path(__file__).resolve().parents[1] / "config" / "pose_node.yaml"


def yaml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value + '"'
    return repr(value)


def main() -> None:
    lines = ["# Parameters of the megapose pose node (pose_node), every one with its default.",
             "# Use: pose_node --ros-args --params-file <this file>   (or the launch file's params_file argument).",
             "# Installed to share/megapose_ros/config/. '/**' applies to the node whatever its name or namespace.",
             *("# " + line for line in textwrap.wrap(
                 f"Live (ros2 param set while running): {', '.join(LIVE_PARAMETERS)}. The others are read at "
                 "start.", 100)),
             "/**:", "  ros__parameters:"]
    for name, (default, description, *_) in PARAMETERS.items():
        lines += ["    # " + line for line in textwrap.wrap(description, 100)]
        if default == STRING_ARRAY:
            lines.append(f'    # {name}: ["obj_000005", "obj_000008"]   (unset = every mesh of meshes_dir)')
        elif name in NAMESPACED_DEFAULTS:   # set here, it would no longer follow the namespace
            lines.append(f"    # {name}: {yaml_value(default)}   (unset = <namespace>/<node name>/)")
        else:
            lines.append(f"    {name}: {yaml_value(default)}")
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
