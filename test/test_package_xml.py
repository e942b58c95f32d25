"""package.xml: a valid format 3 manifest (parsed and checked by catkin_pkg, as rosdep and colcon read it),
with a dependency for every package the code imports."""
import ast
import os

from ros_helpers import REPO


def _top_level_imports(root) -> set[str]:
    names = set()
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
    return names


def test_manifest_is_valid_format_3_with_the_rosdep_keys(monkeypatch):
    from catkin_pkg.package import parse_package
    warnings = []
    package = parse_package(str(REPO / "package.xml"), warnings=warnings)
    assert warnings == []
    package.validate()
    assert package.package_format == 3 and package.name == "megapose_ros"
    monkeypatch.delenv("MEGAPOSE_TRAINING", raising=False)
    package.evaluate_conditions(dict(os.environ))
    runtime = {d.name for d in package.exec_depends if d.evaluated_condition}
    # Each third-party import of the shipped code -> the key that provides it.
    keys = {"numpy": "python3-numpy", "scipy": "python3-scipy", "cv2": "python3-opencv", "yaml": "python3-yaml",
            "tqdm": "python3-tqdm", "matplotlib": "python3-matplotlib", "PIL": "python3-pil",
            "OpenGL": "python3-opengl", "trimesh": "python3-trimesh-pip", "torch": "python3-pytorch-pip",
            "pyrender": "python3-pyrender-pip", "numba": "python3-numba", "threadpoolctl": "python3-threadpoolctl",
            "rclpy": "rclpy", "ament_index_python": "ament_index_python",
            "builtin_interfaces": "builtin_interfaces", "rcl_interfaces": "rcl_interfaces",
            "sensor_msgs": "sensor_msgs", "geometry_msgs": "geometry_msgs", "std_msgs": "std_msgs",
            "std_srvs": "std_srvs", "vision_msgs": "vision_msgs", "visualization_msgs": "visualization_msgs",
            "diagnostic_msgs": "diagnostic_msgs", "tf2_msgs": "tf2_msgs", "launch": "launch",
            "shape_msgs": "shape_msgs", "moveit_msgs": "moveit_msgs", "lifecycle_msgs": "lifecycle_msgs",
            "launch_ros": "launch_ros", "pybullet": "python3-pybullet-pip", "pybullet_data": "python3-pybullet-pip"}
    imported = set()
    for folder in ("megapose_core", "megapose_ros", "msg_adapters", "launch"):
        imported |= _top_level_imports(REPO / folder)
    import sys
    stdlib = set(sys.stdlib_module_names) | {"megapose_core", "megapose_ros", "msg_adapters", "__future__"}
    third_party = imported - stdlib
    assert third_party <= set(keys), f"imports without a key: {sorted(third_party - set(keys))}"
    training_only = {"python3-pybullet-pip"}
    assert {keys[m] for m in third_party} - training_only <= runtime
    assert not training_only & runtime                       # only with MEGAPOSE_TRAINING=1
    package.evaluate_conditions({"MEGAPOSE_TRAINING": "1"})
    assert training_only <= {d.name for d in package.exec_depends if d.evaluated_condition}
