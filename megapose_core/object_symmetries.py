"""Symmetries of object meshes, and the equivalent pose nearest a reference (pure numpy, no ROS).

A symmetric object looks the same in the poses ``TCO @ S`` for each of its symmetry transforms ``S``
(object frame): a can about its axis, a box turned by 180°. An estimator may return any of them, so a
tracked object's published pose can flip between frames; `nearest_equivalent_pose` picks, of the
equivalent poses, the one whose rotation is nearest the previous published pose.

Where the symmetries come from (`load_symmetries`), for each mesh label of ``meshes_dir``:
- ``models_info.json`` beside the meshes (BOP): ``symmetries_discrete`` (4x4 row-major, mesh units) and
  ``symmetries_continuous`` (``{"axis": [3], "offset": [3]}``), for label ``obj_000005`` under key ``"5"``
  (or under the label itself);
- ``symmetries.yaml`` beside the meshes, one entry per label with the same two keys (it wins over
  models_info.json for the labels it names), e.g.::

      mug: {symmetries_continuous: [{axis: [0, 0, 1], offset: [0, 0, 0]}]}
      box: {symmetries_discrete: [[-1, 0, 0, 0,  0, -1, 0, 0,  0, 0, 1, 0,  0, 0, 0, 1]]}

The render-and-compare score and the ICP treat equivalent poses alike by construction: both compare
renders or points of the mesh, which are the same in every equivalent pose.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

MODELS_INFO = "models_info.json"
SYMMETRIES_YAML = "symmetries.yaml"


@dataclass(frozen=True)
class ObjectSymmetries:
    """discrete: [D, 4, 4] float64 object-frame transforms (metres), the identity first, with the
    inverses (a measured half turn made exact, see `_snapped_half_turn`).
    continuous: [C, 3] unit axes and [C, 3] offsets (metres, a point on each axis); C is 0 or 1 for a
    rigid object (two axes make every rotation equivalent: see `nearest_equivalent_pose`)."""
    discrete: np.ndarray = field(default_factory=lambda: np.eye(4)[None])
    axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def is_symmetric(self) -> bool:
        return len(self.discrete) > 1 or len(self.axes) > 0


def symmetries_from_model_info(info: Mapping, unit_scale: float = 0.001) -> ObjectSymmetries:
    """BOP ``models_info.json`` entry (translations in mesh units, times `unit_scale` = metres).

    Raises:
        ValueError: a discrete symmetry that is not a rigid 4x4 transform, or a zero axis.
    """
    discrete = [np.eye(4)]
    for m in info.get("symmetries_discrete") or []:
        T = np.asarray(m, dtype=np.float64).reshape(4, 4).copy()
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-2 or np.linalg.det(R) <= 0:
            raise ValueError(f"discrete symmetry {np.asarray(m).tolist()} is not a rotation")
        U, _, Vt = np.linalg.svd(R)   # BOP stores 6 digits: make it exactly orthonormal
        T[:3, :3] = U @ Vt
        T[:3, 3] *= unit_scale
        T[3] = (0, 0, 0, 1)
        discrete.append(T)
    # The group holds the inverses too. A measured half turn (BOP: 178.5° for the LM-O glue) is made an
    # exact one about its axis: otherwise undoing an estimate turned by it can leave 3° (twice the error).
    for i, T in enumerate(discrete[1:], start=1):
        discrete[i] = _snapped_half_turn(T)
    for T in discrete[1:]:
        inverse = np.linalg.inv(T)
        if not any(np.allclose(inverse, other, atol=1e-6) for other in discrete):
            discrete.append(inverse)
    axes, offsets = [], []
    for c in info.get("symmetries_continuous") or []:
        a = np.asarray(c["axis"], dtype=np.float64).reshape(3)
        if not np.linalg.norm(a) > 0:
            raise ValueError(f"continuous symmetry axis must be non-zero, got {c['axis']}")
        axes.append(a / np.linalg.norm(a))
        offsets.append(np.asarray(c.get("offset", (0, 0, 0)), dtype=np.float64).reshape(3) * unit_scale)
    return ObjectSymmetries(np.stack(discrete), np.array(axes).reshape(-1, 3), np.array(offsets).reshape(-1, 3))


HALF_TURN_SNAP_DEG = 5.0


def _snapped_half_turn(T: np.ndarray) -> np.ndarray:
    """A [4, 4] symmetry whose rotation is within HALF_TURN_SNAP_DEG of 180° -> the exact half turn about
    the same axis, translation made perpendicular to it (so the transform squares to the identity)."""
    R = T[:3, :3]
    if math.degrees(rotation_angle(np.eye(3), R)) < 180.0 - HALF_TURN_SNAP_DEG:
        return T
    w, v = np.linalg.eigh((R + R.T) / 2)   # a half turn R = 2 a aᵀ - I: the axis is the eigenvector of eigenvalue 1
    a = v[:, int(np.argmax(w))]
    out = np.eye(4)
    out[:3, :3] = 2.0 * np.outer(a, a) - np.eye(3)
    out[:3, 3] = T[:3, 3] - a * (a @ T[:3, 3])
    return out


def _model_info_key(label: str) -> str:
    match = re.fullmatch(r"obj_0*(\d+)", label)
    return match.group(1) if match else label


def load_symmetries(meshes_dir: str | Path, labels: Iterable[str], unit_scale: float = 0.001
                    ) -> dict[str, ObjectSymmetries]:
    """{label: symmetries} of the symmetric labels among `labels` (see the module docstring); labels
    without symmetries are left out.

    Raises:
        ValueError: a file that cannot be read or an entry that is not a valid symmetry.
    """
    import yaml
    root = Path(meshes_dir)
    entries: dict[str, Mapping] = {}
    info_path = root / MODELS_INFO
    if info_path.is_file():
        try:
            info = json.loads(info_path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{info_path}: {e}") from None
        for label in labels:
            key = _model_info_key(label)
            if key in info or label in info:
                entries[label] = info.get(key, info.get(label))
    yaml_path = root / SYMMETRIES_YAML
    if yaml_path.is_file():
        try:
            data = yaml.safe_load(yaml_path.read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise ValueError(f"{yaml_path}: {e}") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"{yaml_path} must map labels to their symmetries")
        entries.update({str(k): v or {} for k, v in data.items() if str(k) in set(labels)})
    out = {}
    for label, entry in entries.items():
        try:
            sym = symmetries_from_model_info(entry, unit_scale)
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"symmetries of {label!r}: {e}") from None
        if sym.is_symmetric:
            out[label] = sym
    return out


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """[3, 3] rotation by `angle` (rad) about the unit `axis` (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    skew = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return c * np.eye(3) + s * skew + (1.0 - c) * np.outer(axis, axis)


def _about_axis(axis: np.ndarray, offset: np.ndarray, angle: float) -> np.ndarray:
    """[4, 4] object-frame rotation by `angle` about the line through `offset` along `axis`."""
    T = np.eye(4)
    T[:3, :3] = _axis_rotation(axis, angle)
    T[:3, 3] = offset - T[:3, :3] @ offset
    return T


def best_axis_angle(M: np.ndarray, axis: np.ndarray) -> float:
    """The angle θ maximising tr(M R(axis, θ)) for M [3, 3], in closed form: with Rodrigues,
    tr(M R) = cos θ (tr M - aᵀMa) + sin θ tr(M [a]x) + aᵀMa, so θ = atan2(tr(M [a]x), tr M - aᵀMa)."""
    skew = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return math.atan2(float(np.trace(M @ skew)), float(np.trace(M) - axis @ M @ axis))


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle (rad) between two rotations [3, 3]."""
    return math.acos(max(-1.0, min(1.0, (float(np.trace(Ra.T @ Rb)) - 1.0) / 2.0)))


def nearest_equivalent_pose(TCO: np.ndarray, TCO_ref: np.ndarray, symmetries: ObjectSymmetries) -> np.ndarray:
    """Of the poses equivalent to `TCO` [4, 4] (``TCO @ S``), the one whose rotation is nearest that of
    `TCO_ref` [4, 4] (largest tr(R_refᵀ R)); exact for a continuous axis (`best_axis_angle`), whose offset
    moves the translation as the object turns about its axis. With two or more continuous axes every
    rotation is equivalent: the reference's rotation is kept, about the first axis's offset point."""
    TCO = np.asarray(TCO, dtype=np.float64)
    R_ref = np.asarray(TCO_ref, dtype=np.float64)[:3, :3]
    if len(symmetries.axes) >= 2:
        out = TCO.copy()
        centre = TCO[:3, :3] @ symmetries.offsets[0] + TCO[:3, 3]   # a fixed point of every symmetry
        out[:3, :3] = R_ref
        out[:3, 3] = centre - R_ref @ symmetries.offsets[0]
        return out
    best, best_trace = TCO, -np.inf
    for D in symmetries.discrete:
        T = TCO @ D
        if len(symmetries.axes):
            # tr(R_refᵀ R D_c(θ)) with R = (TCO D)[:3, :3]: maximise over θ
            theta = best_axis_angle(R_ref.T @ T[:3, :3], symmetries.axes[0])
            T = T @ _about_axis(symmetries.axes[0], symmetries.offsets[0], theta)
        trace = float(np.trace(R_ref.T @ T[:3, :3]))
        if trace > best_trace + 1e-12:
            best, best_trace = T, trace
    return best


class SymmetricPoseFilter:
    """Per track id, the pose published last; `publishable` returns the equivalent pose nearest it, so a
    symmetric object does not flip between frames. Labels without symmetries pass unchanged."""

    def __init__(self, symmetries: Mapping[str, ObjectSymmetries]):
        self.symmetries = dict(symmetries)
        self._last: dict[int, np.ndarray] = {}

    def publishable(self, tracks: Iterable[tuple[int, str, np.ndarray]]) -> list[np.ndarray]:
        """[(track id, label, TCO [4, 4])] of one frame -> the poses to publish, in order; tracks absent
        from this frame are forgotten."""
        out, last = [], {}
        for track_id, label, TCO in tracks:
            sym = self.symmetries.get(label)
            if sym is not None and track_id in self._last:
                TCO = nearest_equivalent_pose(TCO, self._last[track_id], sym)
            last[track_id] = np.asarray(TCO, dtype=np.float64)
            out.append(last[track_id])
        self._last = last
        return out

    def reset(self) -> None:
        self._last.clear()
