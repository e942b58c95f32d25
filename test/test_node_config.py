"""Start-up and run-time configuration of the node: the installed params file (every parameter with its
default), starting from it with --params-file, live parameters set and refused through the node's
parameter services from this process, and the launch file (checked against the node's parameters with
stand-ins for the launch packages, which are not installable here)."""
import ast
import random

import pytest
import yaml

from megapose_core.examples import bundled_example
from megapose_ros.client import PoseNodeClient, PoseNodeProcess, ros_process_env
from megapose_ros.parameters import LIVE_PARAMETERS, NAMESPACED_DEFAULTS, PARAMETERS, STRING_ARRAY
from launch_stand_in import LaunchFile
from ros_helpers import REPO

NODE_EXE = REPO / "install" / "megapose_ros" / "lib" / "megapose_ros" / "pose_node"
SHARE = REPO / "install" / "megapose_ros" / "share" / "megapose_ros"


def test_params_file_lists_every_parameter_with_its_default():
    for path in (REPO / "config" / "pose_node.yaml", SHARE / "config" / "pose_node.yaml"):
        text = path.read_text()
        values = yaml.safe_load(text)["/**"]["ros__parameters"]
        for name, p in PARAMETERS.items():
            default = p.default
            if default == STRING_ARRAY or name in NAMESPACED_DEFAULTS:
                assert f"# {name}:" in text and name not in values   # documented, unset by default
            else:
                assert name in values and values[name] == default and type(values[name]) is type(default), name
        assert set(values) <= set(PARAMETERS)


def _call(node, srv_type, name, request, timeout_s=10.0):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    client = node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=timeout_s), name
    future = client.call_async(request)
    executor = SingleThreadedExecutor(context=node.context)
    rclpy.spin_until_future_complete(node, future, executor=executor, timeout_sec=timeout_s)
    executor.shutdown()
    node.destroy_client(client)
    assert future.done(), name
    return future.result()


@pytest.mark.timeout(120)
def test_params_file_start_and_live_parameters(tmp_path):
    import rclpy
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    ex = bundled_example()
    config = yaml.safe_load((SHARE / "config" / "pose_node.yaml").read_text())
    p = config["/**"]["ros__parameters"]
    p.update(meshes_dir=str(ex.meshes_dir), model="geometric", use_depth=True, score_threshold=0.42,
             so3_grid_size=72, reliable_qos=True, diagnostics_period_s=0.2)
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(config))
    domain = random.randint(100, 199)
    node = PoseNodeProcess({}, ros_process_env(domain), executable=[NODE_EXE, "--ros-args", "--params-file", params_file],
                           log_path=tmp_path / "node.log")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        with PoseNodeClient(domain, reliable=True, use_depth=True) as client:
            assert client.wait_ready(60) == "ready", node.log_text()[-2000:]
            assert client.diagnostics["model"] == "geometric"
        me = rclpy.create_node("param_client", context=context)

        def get(*names):
            res = _call(me, GetParameters, "/megapose/get_parameters", GetParameters.Request(names=list(names)))
            return [v.double_value if v.type == ParameterType.PARAMETER_DOUBLE else
                    v.integer_value if v.type == ParameterType.PARAMETER_INTEGER else
                    v.bool_value if v.type == ParameterType.PARAMETER_BOOL else v.string_value for v in res.values]

        def set_(name, value):
            v = ParameterValue()
            if isinstance(value, bool):
                v.type, v.bool_value = ParameterType.PARAMETER_BOOL, value
            elif isinstance(value, int):
                v.type, v.integer_value = ParameterType.PARAMETER_INTEGER, value
            elif isinstance(value, float):
                v.type, v.double_value = ParameterType.PARAMETER_DOUBLE, value
            else:
                v.type, v.string_value = ParameterType.PARAMETER_STRING, value
            res = _call(me, SetParameters, "/megapose/set_parameters",
                        SetParameters.Request(parameters=[ParameterMsg(name=name, value=v)]))
            return res.results[0]

        # From the params file.
        assert get("score_threshold", "so3_grid_size", "model", "use_depth") == [0.42, 72, "geometric", True]
        # Live: accepted and in effect; bad values refused with a reason, the old value kept.
        for name, value in (("score_threshold", 0.55), ("n_refiner_iterations", 2), ("track_refiner_iterations", 3),
                            ("mode", "track"), ("publish_overlay", True), ("publish_tf", False),
                            ("lost_after_frames", 4), ("low_score_frames", 0)):
            r = set_(name, value)
            assert r.successful, (name, r.reason)
            assert get(name) == [value]
        for name, value, why in (("score_threshold", 1.5, "[0, 1]"), ("mode", "sometimes", "estimate or track"),
                                 ("lost_after_frames", 0, ">= 1"), ("n_refiner_iterations", -1, ">= 0"),
                                 ("low_score_frames", -1, ">= 0")):
            r = set_(name, value)
            assert not r.successful and why in r.reason, (name, r.reason)
        assert get("score_threshold", "mode") == [0.55, "track"]
        # Start-only parameters: refused, with the reason.
        for name, value in (("meshes_dir", "/elsewhere"), ("model", "random"), ("device", "cuda")):
            r = set_(name, value)
            assert not r.successful and "restart" in r.reason, (name, r.reason)
        assert get("model") == ["geometric"]
        assert "parameter score_threshold = 0.55" in node.log_text()
        me.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        code, _ = node.stop()
    assert code == 0, node.log_text()[-2000:]
    assert set(LIVE_PARAMETERS) <= set(PARAMETERS)


# ---------------------------------------------------------------- launch file, with stand-ins
def test_launch_file_arguments_match_the_node(monkeypatch):
    path = SHARE / "launch" / "pose_node.launch.py"
    assert path.read_text() == (REPO / "launch" / "pose_node.launch.py").read_text()
    imported = {n.module.split(".")[0] for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name.split(".")[0] for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Import)
                 for a in n.names}
    assert imported == {"launch", "launch_ros"}
    launch = LaunchFile(monkeypatch, path)
    assert {"params_file", "image", "camera_info", "depth", "detections", "model", "models_dir", "meshes_dir",
            "device", "respawn", "respawn_delay"} <= set(launch.declared)
    param_args = set(launch.namespace["PARAMETER_ARGUMENTS"])
    assert param_args <= set(PARAMETERS)
    # The node it starts: the installed executable, the params file, the given parameters, the remaps; no
    # respawn unless asked for.
    node = launch.node(params_file="/p.yaml", image="/cam/color", camera_info="/cam/info", depth="/cam/depth",
                       detections="/det", model="geometric", use_depth="true")
    assert (node.kwargs["package"], node.kwargs["executable"]) == ("megapose_ros", "pose_node")
    assert node.kwargs["parameters"] == ["/p.yaml", {"model": "geometric", "use_depth": True}]
    assert dict(node.kwargs["remappings"]) == {"image": "/cam/color", "camera_info": "/cam/info",
                                               "depth": "/cam/depth", "detections": "/det"}
    assert launch.declared["respawn"] == "false" and node.kwargs["respawn"] is False
    assert launch.node(respawn="true", respawn_delay="3").kwargs["respawn"] is True
    assert launch.node(respawn="true", respawn_delay="3").kwargs["respawn_delay"] == 3.0
    # The grasp-pipeline switches (booleans as booleans, the label map as the string the node parses).
    node = launch.node(params_file="/p.yaml", model="geometric", use_depth="true", publish_collision_objects="true",
                       autostart="false", label_map="/maps/coco.yaml")
    assert node.kwargs["parameters"][1] == {"model": "geometric", "use_depth": True, "publish_collision_objects": True,
                                            "autostart": False, "label_map": "/maps/coco.yaml"}
