"""The pose node's parameters: one schema (default, description, the rule a value must follow, whether it
may change while the node runs) and one validator, used at start and for live updates alike (pure Python,
no ROS imports: ``scripts/make_params_yaml.py`` writes ``config/pose_node.yaml`` from it)."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

from megapose_ros.label_map import parse_label_map

SO3_GRID_SIZES = (72, 512, 576, 4608)  # megapose_core.hypotheses.SO3_GRID_SIZES (+ 512, an alias of 576)
INTRINSICS_SOURCES = ("auto", "k", "p")  # msg_adapters.camera_info.INTRINSICS_SOURCES
COLLISION_MESH_MAX_FACES = 1000  # triangles of a planning-scene mesh (collision checks scale with it)
STRING_ARRAY = "string_array"    # default of a parameter declared by type only (unset = empty)


class ConfigError(ValueError):
    """A parameter value the node cannot run with."""


class NodeParameter(NamedTuple):
    """``default`` (its type is the parameter's; ``STRING_ARRAY``: a string array, unset by default),
    ``description``, ``check`` (value -> ok) with the ``rule`` it states, ``live``: may be set while the
    node runs (else read at start, and a change is refused with "restart the node")."""

    default: Any
    description: str
    check: Callable[[Any], bool] | None = None
    rule: str = ""
    live: bool = False


def _at_least(n):
    return lambda v: v >= n


def _one_of(*values):
    return lambda v: v in values


PARAMETERS: dict[str, NodeParameter] = {
    "meshes_dir": NodeParameter("", "Folder of object meshes: <label>.ply|obj|... or <label>/<one mesh file> "
                                "(required).", bool, "is required"),
    "mesh_units": NodeParameter("mm", "Units of the mesh files: mm | m.", _one_of("mm", "m"), "must be mm or m"),
    "mode": NodeParameter("estimate", "estimate: full estimate on every frame; track: refine each object from its "
                          "previous pose, full estimate only for new or lost objects. Live; whether frames may go "
                          "without detections (track_without_detections) is decided by the mode at start.",
                          _one_of("estimate", "track"), "must be estimate or track", live=True),
    "device": NodeParameter("cpu", "Torch device: cpu | cuda | cuda:N.",
                            lambda v: v == "cpu" or str(v).startswith("cuda"), "must be cpu, cuda or cuda:N"),
    "model": NodeParameter("default", "Model: 'default' (the bundled one; with use_depth and no trained default "
                           "installed, 'geometric'), 'geometric' (training-free RGB-D: depth scoring + ICP, needs "
                           "use_depth), 'random' (smoke test: random ResNet-34 weights), 'random:<backbone_str>' "
                           "(random weights of a smaller backbone, e.g. random:resnet18_width=0.25) or an official "
                           "name such as megapose-1.0-RGB (then its checkpoints are read from models_dir)."),
    "coarse_run_dir": NodeParameter("", "Training run folder of the coarse network (official layout: config.yaml "
                                    "+ checkpoint.pth.tar, e.g. written by megapose-train). Give both run folders "
                                    "or neither; together they replace `model`."),
    "refiner_run_dir": NodeParameter("", "Training run folder of the refiner network (see coarse_run_dir)."),
    "models_dir": NodeParameter("", "Folder holding the official checkpoints (megapose-models/<run_id>/); empty = "
                                "the estimator's default."),
    "so3_grid_size": NodeParameter(576, "Coarse rotation hypotheses per detection: 72, 576 or 4608 (fewer is "
                                   "faster).", _one_of(*SO3_GRID_SIZES), f"must be one of {SO3_GRID_SIZES}"),
    "n_pose_hypotheses": NodeParameter(0, "Best coarse hypotheses refined per detection; 0 = the model's default "
                                       "(1, or 5 for the multi-hypothesis models).", _at_least(0),
                                       "must be >= 0 (0 = the model's default)"),
    "dtype": NodeParameter("auto", "Network precision: auto (bf16 on CUDA and on CPUs with native bf16, else "
                           "fp32) | fp32 | bf16.", _one_of("auto", "fp32", "bf16"), "must be auto, fp32 or bf16"),
    "n_refiner_iterations": NodeParameter(5, "Refiner iterations of a full estimate.", _at_least(0),
                                          "must be >= 0", live=True),
    "track_refiner_iterations": NodeParameter(1, "Refiner iterations per frame for a tracked object (mode "
                                              "track).", _at_least(0), "must be >= 0", live=True),
    "score_threshold": NodeParameter(0.3, "Mode track: an object whose pose score falls below this is "
                                     "re-initialised from its detection (without one: held, then dropped, see "
                                     "low_score_frames).", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]",
                                     live=True),
    "lost_after_frames": NodeParameter(10, "Mode track: a tracked object is dropped after this many frames in a "
                                       "row whose detections have none of its label (frames without any "
                                       "detections message do not count).", _at_least(1), "must be >= 1",
                                       live=True),
    "low_score_frames": NodeParameter(2, "Mode track: a tracked object without a detection whose score falls "
                                      "below score_threshold is held (kept at its last pose that passed, not "
                                      "published) for up to this many frames in a row before it is dropped: a "
                                      "blurred or briefly occluded frame does not lose it. 0: dropped at the "
                                      "first such frame. Live.", _at_least(0), "must be >= 0", live=True),
    "max_new_objects_per_frame": NodeParameter(1, "Mode track: at most this many new objects get their (slow) "
                                               "full estimate per frame, the others on the next frames while the "
                                               "ones found are tracked: the first pose comes after one estimate. "
                                               "0: all at once. Live.", _at_least(0), "must be >= 0", live=True),
    "reinit_iou_threshold": NodeParameter(0.3, "Mode track: re-initialise an object when the IoU between its "
                                          "detection box and the box of its projected pose is below this.",
                                          lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
    "track_without_detections": NodeParameter(True, "Mode track: a frame (image + camera_info) whose detections "
                                              "do not arrive in time is still processed for the objects already "
                                              "tracked (refiner only). False: every frame needs its detections."),
    "detections_timeout_s": NodeParameter(0.1, "Mode track with track_without_detections: a frame is processed "
                                          "without detections once a message of any input stream stamped more "
                                          "than this (and more than sync_tolerance_s) after it has arrived. Keep "
                                          "it above the detector's latency: detections arriving later than that "
                                          "are dropped as late.", _at_least(0), "must be >= 0"),
    "detections_wall_timeout_s": NodeParameter(-1.0, "Mode track with track_without_detections, while objects "
                                               "are tracked: also process a frame without detections once its "
                                               "image has waited this long (wall clock) for them, instead of until "
                                               "the next frame arrives (lower latency with a live camera; "
                                               "detections arriving later are dropped as late). Negative: off "
                                               "(stamp time only, as for a replayed bag)."),
    "skip_stale_frames": NodeParameter(True, "Mode track, frames without detections: skip a frame that has waited "
                                       "more than half an input period for the worker and serve the next one "
                                       "fresh (lower latency when processing takes about a frame period). Only "
                                       "while processing takes under 1.2 input periods and never twice in a row, "
                                       "so at least 2 of 3 frames are still processed. False: always process the "
                                       "newest frame."),
    "use_depth": NodeParameter(False, "Also subscribe to depth (16UC1 mm or 32FC1 m) and give it to the "
                               "estimator."),
    "detections_source": NodeParameter("topic", "Where the objects to estimate come from: topic (a detector's "
                                       "Detection2DArray on `detections`) | depth (no detector: the model finds its "
                                       "meshes in the depth image itself, publishes what it tried on ~/proposals; "
                                       "needs use_depth and the geometric model).", _one_of("topic", "depth"),
                                       "must be topic or depth"),
    "search_period_s": NodeParameter(2.0, "detections_source depth, mode track: the search for new objects runs "
                                     "again in the background this often (and at once when a track is lost), "
                                     "while the objects found are tracked. Live.", lambda v: v > 0, "must be > 0",
                                     live=True),
    "max_instances": NodeParameter(1, "detections_source depth: at most this many objects of each label are "
                                   "looked for.", _at_least(1), "must be >= 1"),
    "labels": NodeParameter(STRING_ARRAY, "Only these labels are estimated (empty or unset = all)."),
    "label_map": NodeParameter("", "Detector class id -> mesh label: an inline YAML map ({\"5\": obj_000005, "
                               "\"cup\": mug}) or the path of a YAML file holding one; ids it does not name are "
                               "taken as mesh labels. Published results carry the mesh label. Empty: class ids "
                               "are the mesh labels."),
    "sync_tolerance_s": NodeParameter(0.01, "Largest stamp difference (s) between the image and the other "
                                      "streams of a set.", _at_least(0), "must be >= 0"),
    "sync_queue_size": NodeParameter(10, "Messages kept per stream while waiting for a complete set.",
                                     _at_least(1), "must be >= 1"),
    "reliable_qos": NodeParameter(False, "Subscribe with reliable QoS instead of the sensor-data (best effort) "
                                  "profile."),
    "intrinsics": NodeParameter("auto", "Which camera_info matrix describes the image: auto (p, the rectified "
                                "camera, when the distortion d is non-zero: the image must then be the rectified "
                                "one, e.g. image_rect; else k) | k | p.", _one_of(*INTRINSICS_SOURCES),
                                f"must be one of {', '.join(INTRINSICS_SOURCES)}"),
    "publish_overlay": NodeParameter(False, "Publish ~/overlay, the input image with the estimated objects "
                                     "drawn.", live=True),
    "publish_tf": NodeParameter(True, "Publish each object as a TF frame on /tf: parent = the image's frame_id, "
                                "stamp = the image stamp, child = <tf_prefix><label> (further instances of a "
                                "label: <tf_prefix><label>_2, _3, ... stable while tracked).", live=True),
    "tf_prefix": NodeParameter("megapose/", "Prefix of the objects' TF child frames. Default: the node's "
                               "namespace and name and a slash, e.g. megapose/ (no namespace) or cam1/megapose/ "
                               "(namespace /cam1)."),
    "autostart": NodeParameter(True, "Configure and activate at start, as an unmanaged node. False: a managed "
                               "node waiting in unconfigured for its lifecycle transitions (configure loads "
                               "meshes and model, activate subscribes and processes, deactivate unsubscribes: no "
                               "CPU, model and tracks kept)."),
    "publish_collision_objects": NodeParameter(False, "Publish each tracked object to MoveIt's planning scene: "
                                               "moveit_msgs/CollisionObject on /collision_object (reliable), id "
                                               "= <tf_prefix><label>[_n], header = the image's, the mesh "
                                               f"decimated to at most {COLLISION_MESH_MAX_FACES} triangles "
                                               "(metres); ADD on first sight, MOVE while tracked, REMOVE when the "
                                               "track is lost, on ~/reset, on the lifecycle cleanup and "
                                               "shutdown, and when the node stops (SIGINT/SIGTERM)."),
    "remove_collision_objects_on_deactivate": NodeParameter(False, "Lifecycle deactivate REMOVEs the collision "
                                                            "objects too (they are added again on the first "
                                                            "frame after activate). Default: kept while "
                                                            "inactive, the objects are still there while the "
                                                            "arm moves. Live.", live=True),
    "num_threads": NodeParameter(0, "Torch CPU threads (0 = torch default).", _at_least(0), "must be >= 0"),
    "diagnostics_period_s": NodeParameter(1.0, "Period of the /diagnostics message (s).", lambda v: v > 0,
                                          "must be > 0"),
    "warn_throttle_s": NodeParameter(5.0, "At most one warning per problem kind per this many seconds."),
}

# Parameters whose default follows the node's namespace and name (PARAMETERS gives it for the default node
# name without a namespace): the params file leaves them unset.
NAMESPACED_DEFAULTS = ("tf_prefix",)

# Parameters that `ros2 param set` may change while the node runs; the others are read once at start.
LIVE_PARAMETERS = tuple(name for name, p in PARAMETERS.items() if p.live)


def value_problem(name: str, value: Any) -> str | None:
    """Why ``value`` is not a valid value of parameter ``name`` ("<name> <rule>, got ..."), or None."""
    p = PARAMETERS[name]
    if p.check is None or p.check(value):
        return None
    return f"{name} {p.rule}, got {value!r}"


def live_update_problem(name: str, value: Any) -> str | None:
    """Why ``ros2 param set`` of ``name`` to ``value`` is refused while the node runs, or None."""
    if name not in PARAMETERS or not PARAMETERS[name].live:
        return (f"{name} is read at start (meshes, model, device, inputs...): restart the node to change it; "
                f"live parameters: {', '.join(LIVE_PARAMETERS)}")
    return value_problem(name, value)


def checked_config(values: dict[str, Any]) -> dict[str, Any]:
    """The node's configuration from the parameter values (name -> value; None for an unset string array):
    labels as a list, empty folders as None, ``label_map_parsed``, ``model_choice`` (the model that will run,
    :func:`megapose_core.estimators.resolve_model`).

    Raises:
        ConfigError: every problem found, joined by "; ".
    """
    cfg = dict(values)
    cfg["labels"] = [str(x) for x in (cfg["labels"] or []) if str(x)]
    for name in ("models_dir", "coarse_run_dir", "refiner_run_dir"):
        cfg[name] = cfg[name] or None
    errors = [problem for name in PARAMETERS if (problem := value_problem(name, cfg[name]))]
    try:
        cfg["label_map_parsed"] = parse_label_map(cfg["label_map"])
    except ValueError as e:
        errors.append(str(e))
    if cfg["detections_source"] == "depth" and not cfg["use_depth"]:
        errors.append("detections_source depth finds the objects in the depth image: set use_depth:=true (and "
                      "remap depth to the depth stream registered to the colour image)")
    from megapose_core.estimators import resolve_model
    try:
        cfg["model_choice"] = resolve_model(cfg["model"], cfg["use_depth"], cfg["coarse_run_dir"],
                                            cfg["refiner_run_dir"])
    except ValueError as e:   # one run folder only; geometric without depth
        errors.append(str(e))
    if errors:
        raise ConfigError("; ".join(errors))
    return cfg
