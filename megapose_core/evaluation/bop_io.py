"""BOP19 results CSV (read / write) and the BOP dataset folder the evaluation needs.

Results format (BOP Challenge 2019 onwards), one estimate per line after an optional header::

    scene_id,im_id,obj_id,score,R,t,time

``R``: 9 numbers, row-major, space-separated (model -> camera rotation); ``t``: 3 numbers in mm;
``time``: seconds per image (-1 when unknown).

Dataset layout (``D``)::

    D/models_eval/models_info.json, obj_XXXXXX.ply          (mm; diameters, symmetries)
    D/<split>/<scene:06d>/scene_gt.json, scene_gt_info.json, scene_camera.json
    D/<split>/<scene:06d>/depth/<im:06d>.png                 (optional; uint16, x depth_scale = mm)
    D/test_targets_bop19.json                                (scene_id, im_id, obj_id, inst_count)
    D/camera.json                                            (optional: width / height)
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Iterable

import numpy as np

BOP19_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


class BopDataError(ValueError):
    """A missing or malformed file of the dataset / results (the message names the file)."""


# --------------------------------------------------------------------------------------------------
# Results CSV
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SkippedRow:
    """A results line that was not used: 1-based ``line`` number, ``reason`` and the raw ``text``."""

    line: int
    reason: str
    text: str


@dataclasses.dataclass
class Bop19Results:
    """Pose estimates as arrays (file order).

    Attributes:
        scene_id, im_id, obj_id: [N] int64.
        score: [N] float64.
        R: [N, 3, 3] float64 model -> camera rotations (as given; not re-orthonormalised).
        t: [N, 3] float64 translations in mm.
        time: [N] float64 seconds (-1 = unknown).
        line: [N] int64 1-based line number in the file (0 for estimates built in memory).
        skipped: lines that could not be parsed (only filled when reading with ``strict=False``).
    """

    scene_id: np.ndarray
    im_id: np.ndarray
    obj_id: np.ndarray
    score: np.ndarray
    R: np.ndarray
    t: np.ndarray
    time: np.ndarray
    line: np.ndarray | None = None
    skipped: list[SkippedRow] = dataclasses.field(default_factory=list)

    def __post_init__(self):
        n = len(self.scene_id)
        self.scene_id = np.asarray(self.scene_id, dtype=np.int64).reshape(n)
        self.im_id = np.asarray(self.im_id, dtype=np.int64).reshape(n)
        self.obj_id = np.asarray(self.obj_id, dtype=np.int64).reshape(n)
        self.score = np.asarray(self.score, dtype=np.float64).reshape(n)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(n, 3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(n, 3)
        self.time = np.asarray(self.time, dtype=np.float64).reshape(n)
        self.line = (np.zeros(n, np.int64) if self.line is None
                     else np.asarray(self.line, dtype=np.int64).reshape(n))

    def __len__(self) -> int:
        return len(self.scene_id)

    @property
    def finite_pose(self) -> np.ndarray:
        """[N] bool: R and t are all finite (NaN / inf poses are evaluated as misses)."""
        return np.isfinite(self.R).all(axis=(1, 2)) & np.isfinite(self.t).all(axis=1)


    @classmethod
    def from_rows(cls, rows: Iterable[dict]) -> "Bop19Results":
        """Build from dicts with keys scene_id, im_id, obj_id, score, R (9 or 3x3), t (3, mm), time (opt.)."""
        rows = list(rows)
        return cls(
            scene_id=[int(r["scene_id"]) for r in rows], im_id=[int(r["im_id"]) for r in rows],
            obj_id=[int(r["obj_id"]) for r in rows], score=[float(r["score"]) for r in rows],
            R=np.array([np.asarray(r["R"], np.float64).reshape(9) for r in rows]).reshape(len(rows), 3, 3),
            t=np.array([np.asarray(r["t"], np.float64).reshape(3) for r in rows]).reshape(len(rows), 3),
            time=[float(r.get("time", -1.0)) for r in rows])


def _parse_row(text: str) -> tuple:
    """One CSV line -> (scene, im, obj, score, R[9], t[3], time). Raises ValueError with a reason."""
    elems = text.split(",")
    if len(elems) != 7:
        raise ValueError(f"expected 7 comma-separated fields, got {len(elems)}")
    try:
        scene_id, im_id, obj_id = int(elems[0]), int(elems[1]), int(elems[2])
    except ValueError:
        raise ValueError("scene_id, im_id and obj_id must be integers") from None
    try:
        score = float(elems[3])
        time = float(elems[6])
    except ValueError:
        raise ValueError("score and time must be numbers") from None
    try:
        R = [float(v) for v in elems[4].split()]
        t = [float(v) for v in elems[5].split()]
    except ValueError:
        raise ValueError("R and t must be space-separated numbers") from None
    if len(R) != 9:
        raise ValueError(f"R must have 9 numbers (row-major 3x3), got {len(R)}")
    if len(t) != 3:
        raise ValueError(f"t must have 3 numbers (mm), got {len(t)}")
    if not math.isfinite(score):
        raise ValueError(f"score is not finite ({elems[3].strip()})")
    return scene_id, im_id, obj_id, score, R, t, time


def read_bop19_csv(path: str | Path, strict: bool = False) -> Bop19Results:
    """Read a BOP19 results CSV.

    The first line is skipped when it contains the header (toolkit rule); blank lines are ignored.
    Rows with a wrong field count, non-numeric fields, R not 9 / t not 3 numbers, or a non-finite
    score are malformed: ``strict=True`` raises :class:`BopDataError` naming the line, otherwise they
    are listed in ``skipped`` (never silently dropped). Rows whose R / t hold NaN or inf are kept (see
    :attr:`Bop19Results.finite_pose`): they take their rank by score and count as misses, as with the
    official toolkit.
    """
    path = Path(path)
    if not path.is_file():
        raise BopDataError(f"results file not found: {path}")
    rows, lines, skipped = [], [], []
    with open(path, "r") as f:
        for line_no, text in enumerate(f, start=1):
            if line_no == 1 and BOP19_HEADER in text.replace(" ", ""):
                continue
            if not text.strip():
                continue
            try:
                rows.append(_parse_row(text))
                lines.append(line_no)
            except ValueError as exc:
                if strict:
                    raise BopDataError(f"{path}:{line_no}: malformed results row ({exc}): {text.strip()[:200]}"
                                       ) from None
                skipped.append(SkippedRow(line_no, str(exc), text.strip()[:200]))
    n = len(rows)
    if n == 0:
        res = Bop19Results(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3, 3)),
                           np.zeros((0, 3)), np.zeros(0), np.zeros(0), skipped)
        return res
    cols = list(zip(*rows))
    return Bop19Results(scene_id=np.array(cols[0]), im_id=np.array(cols[1]), obj_id=np.array(cols[2]),
                        score=np.array(cols[3]), R=np.array(cols[4]).reshape(n, 3, 3),
                        t=np.array(cols[5]).reshape(n, 3), time=np.array(cols[6]), line=np.array(lines),
                        skipped=skipped)


def _fmt(v: float) -> str:
    return repr(float(v))


def write_bop19_csv(path: str | Path, results: Bop19Results) -> Path:
    """Write ``results`` as a BOP19 CSV (header + one line per estimate; floats round-trip exactly)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [BOP19_HEADER]
    for i in range(len(results)):
        lines.append(",".join([
            str(int(results.scene_id[i])), str(int(results.im_id[i])), str(int(results.obj_id[i])),
            _fmt(results.score[i]), " ".join(_fmt(v) for v in results.R[i].reshape(9)),
            " ".join(_fmt(v) for v in results.t[i].reshape(3)), _fmt(results.time[i])]))
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------------
# PLY vertices
# --------------------------------------------------------------------------------------------------
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply_vertices(path: str | Path) -> np.ndarray:
    """[N, 3] float64 vertex positions of a PLY file (ascii or binary), all vertices in file order.

    The toolkit evaluates on every vertex of ``models_eval`` (no merging), so this reads them raw
    (trimesh with processing would merge duplicates and change ADD / Proj means).
    """
    path = Path(path)
    if not path.is_file():
        raise BopDataError(f"model file not found: {path}")
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise BopDataError(f"not a PLY file: {path}")
        fmt, elements, current = None, [], None
        while True:
            raw = f.readline()
            if not raw:
                raise BopDataError(f"PLY header without end_header: {path}")
            words = raw.decode("ascii", "replace").split()
            if not words:
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                current = [words[1], int(words[2]), []]
                elements.append(current)
            elif words[0] == "property" and current is not None:
                if words[1] == "list":
                    current[2].append(("list", words[2], words[3], words[4]))
                else:
                    current[2].append((words[2], words[1]))
            elif words[0] == "end_header":
                break
        if not elements or elements[0][0] != "vertex":
            raise BopDataError(f"PLY file without a leading vertex element: {path}")
        name, count, props = elements[0]
        if any(p[0] == "list" for p in props):
            raise BopDataError(f"PLY vertex element with list properties is not supported: {path}")
        names = [p[0] for p in props]
        if not {"x", "y", "z"} <= set(names):
            raise BopDataError(f"PLY vertices lack x/y/z: {path}")
        if fmt == "ascii":
            data = np.loadtxt(f, dtype=np.float64, max_rows=count, ndmin=2)
            if data.shape[0] != count:
                raise BopDataError(f"PLY file {path}: expected {count} vertices, read {data.shape[0]}")
            cols = [names.index(c) for c in ("x", "y", "z")]
            return np.ascontiguousarray(data[:, cols])
        if fmt not in ("binary_little_endian", "binary_big_endian"):
            raise BopDataError(f"unknown PLY format {fmt!r}: {path}")
        endian = "<" if fmt == "binary_little_endian" else ">"
        try:
            dtype = np.dtype([(n, endian + _PLY_TYPES[t]) for n, t in props])
        except KeyError as exc:
            raise BopDataError(f"unknown PLY property type {exc} in {path}") from None
        buf = f.read(dtype.itemsize * count)
        if len(buf) != dtype.itemsize * count:
            raise BopDataError(f"PLY file {path} is truncated ({count} vertices announced)")
        data = np.frombuffer(buf, dtype=dtype, count=count)
        return np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)


# --------------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Target:
    """One BOP19 target: ``inst_count`` instances of ``obj_id`` to localise in image (scene_id, im_id)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclasses.dataclass
class SceneData:
    """GT of one scene.

    Attributes:
        gt: im_id -> list of (obj_id, R [3, 3] float64, t [3] float64 mm), in file order (= gt_id).
        visib_fract: im_id -> [n_gt] float64 visible fractions (scene_gt_info.json).
        K: im_id -> [3, 3] float64 intrinsics.
        depth_scale: im_id -> float (depth PNG units -> mm).
    """

    scene_id: int
    gt: dict
    visib_fract: dict
    K: dict
    depth_scale: dict


def _load_json(path: Path, what: str):
    if not path.is_file():
        raise BopDataError(f"{what} not found: {path}")
    try:
        with open(path, "r") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise BopDataError(f"{what} is not valid JSON ({exc}): {path}") from None


class BopDataset:
    """A BOP dataset folder (see module docstring). Scenes are loaded lazily and cached."""

    def __init__(self, root: str | Path, split: str = "test", targets_filename: str = "test_targets_bop19.json",
                 models_dirname: str = "models_eval"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopDataError(f"BOP dataset folder not found: {self.root}")
        self.split = split
        self.models_dir = self.root / models_dirname
        info = _load_json(self.models_dir / "models_info.json", "models_info.json")
        try:
            self.models_info: dict[int, dict] = {int(k): v for k, v in info.items()}
        except (AttributeError, ValueError):
            raise BopDataError(f"models_info.json must map integer object ids to dicts: {self.models_dir}") from None
        for obj_id, mi in self.models_info.items():
            if "diameter" not in mi or not float(mi["diameter"]) > 0:
                raise BopDataError(f"models_info.json: object {obj_id} has no positive 'diameter'")
        self.targets_path = self.root / targets_filename
        raw_targets = _load_json(self.targets_path, "targets file")
        try:
            self.targets = [Target(int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]),
                                   int(t.get("inst_count", 1))) for t in raw_targets]
        except (TypeError, KeyError, ValueError) as exc:
            raise BopDataError(f"malformed targets file {self.targets_path}: {exc}") from None
        seen: set = set()
        for t in self.targets:
            key = (t.scene_id, t.im_id, t.obj_id)
            if key in seen:
                raise BopDataError(f"targets file {self.targets_path} lists (scene {t.scene_id}, image {t.im_id}, "
                                   f"object {t.obj_id}) twice")
            if t.inst_count < 1:
                raise BopDataError(f"targets file {self.targets_path}: inst_count {t.inst_count} < 1 for {key}")
            seen.add(key)
        unknown = sorted({t.obj_id for t in self.targets} - set(self.models_info))
        if unknown:
            raise BopDataError(f"targets file {self.targets_path} names object ids {unknown} "
                               f"absent from models_info.json ({sorted(self.models_info)})")
        self._scenes: dict[int, SceneData] = {}
        self._points: dict[int, np.ndarray] = {}
        cam_path = self.root / "camera.json"
        self.camera = _load_json(cam_path, "camera.json") if cam_path.is_file() else None

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def diameter(self, obj_id: int) -> float:
        return float(self.models_info[obj_id]["diameter"])

    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / f"{scene_id:06d}"

    def scene(self, scene_id: int) -> SceneData:
        if scene_id in self._scenes:
            return self._scenes[scene_id]
        d = self.scene_dir(scene_id)
        gt_raw = _load_json(d / "scene_gt.json", "scene_gt.json")
        info_raw = _load_json(d / "scene_gt_info.json", "scene_gt_info.json")
        cam_raw = _load_json(d / "scene_camera.json", "scene_camera.json")
        gt, visib, K, scale = {}, {}, {}, {}
        try:
            for im_key, insts in gt_raw.items():
                gt[int(im_key)] = [(int(g["obj_id"]), np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                                    np.asarray(g["cam_t_m2c"], np.float64).reshape(3)) for g in insts]
            for im_key, insts in info_raw.items():
                visib[int(im_key)] = np.asarray([float(g["visib_fract"]) for g in insts], np.float64)
            for im_key, cam in cam_raw.items():
                K[int(im_key)] = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
                scale[int(im_key)] = float(cam.get("depth_scale", 1.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise BopDataError(f"malformed GT / camera files in {d}: {exc!r}") from None
        for im_id, insts in gt.items():
            if im_id in visib and len(visib[im_id]) != len(insts):
                raise BopDataError(f"{d}: image {im_id} has {len(insts)} GT poses but "
                                   f"{len(visib[im_id])} scene_gt_info entries")
        self._scenes[scene_id] = SceneData(scene_id, gt, visib, K, scale)
        return self._scenes[scene_id]

    def image_gt(self, scene_id: int, im_id: int):
        """(gt list, visib_fract [n_gt], K [3, 3]) of one image; raises BopDataError when absent."""
        s = self.scene(scene_id)
        d = self.scene_dir(scene_id)
        if im_id not in s.gt:
            raise BopDataError(f"image {im_id} of scene {scene_id} is a target but has no entry in {d}/scene_gt.json")
        if im_id not in s.visib_fract:
            raise BopDataError(f"image {im_id} of scene {scene_id} has no entry in {d}/scene_gt_info.json")
        if im_id not in s.K:
            raise BopDataError(f"image {im_id} of scene {scene_id} has no entry in {d}/scene_camera.json")
        return s.gt[im_id], s.visib_fract[im_id], s.K[im_id]

    def model_points(self, obj_id: int) -> np.ndarray:
        """[N, 3] float64 mm: all vertices of ``models_eval/obj_XXXXXX.ply``."""
        if obj_id not in self._points:
            if obj_id not in self.models_info:
                raise BopDataError(f"object {obj_id} is not in models_info.json")
            self._points[obj_id] = read_ply_vertices(self.models_dir / f"obj_{obj_id:06d}.ply")
        return self._points[obj_id]

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        """The depth image of (scene, image) if the dataset has one, else None."""
        for ext in (".png", ".tif", ".tiff"):
            p = self.scene_dir(scene_id) / "depth" / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
        return None

    def load_depth_mm(self, scene_id: int, im_id: int) -> np.ndarray:
        """[H, W] float32 depth in mm (0 = no measurement), like the toolkit's ``load_depth * depth_scale``."""
        import cv2  # local: only VSD needs images
        p = self.depth_path(scene_id, im_id)
        if p is None:
            raise BopDataError(f"no depth image for scene {scene_id} image {im_id} in {self.scene_dir(scene_id)}/depth")
        im = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
        if im is None or im.ndim != 2:
            raise BopDataError(f"cannot read a single-channel depth image: {p}")
        scale = self.scene(scene_id).depth_scale.get(im_id, 1.0)
        return im.astype(np.float32) * np.float32(scale) if scale != 1.0 else im.astype(np.float32)

    def image_size(self, scene_id: int, im_id: int) -> tuple[int, int]:
        """(width, height) of the images: camera.json, else the depth / rgb / gray image of the scene."""
        if self.camera is not None and "width" in self.camera and "height" in self.camera:
            return int(self.camera["width"]), int(self.camera["height"])
        import cv2
        d = self.scene_dir(scene_id)
        candidates = [self.depth_path(scene_id, im_id)]
        for sub in ("rgb", "gray", "depth"):
            if (d / sub).is_dir():
                candidates += sorted((d / sub).iterdir())[:1]
        for p in candidates:
            if p is not None and p.is_file():
                im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if im is not None:
                    return int(im.shape[1]), int(im.shape[0])
        raise BopDataError(f"cannot tell the image size: no camera.json in {self.root} and no image in {d}")


