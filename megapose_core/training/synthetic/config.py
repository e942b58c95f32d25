"""Options of a synthetic dataset (everything that changes its content), stored next to its scenes.

``<dataset>/<split>_synt/synt_config.json`` holds :meth:`SyntheticConfig.to_dict`; resuming into a
folder made with other options is refused (the scenes would not be a function of one config).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from megapose_core.training.synthetic.catalog import SPLITS

FORMAT_VERSION = 1
CONFIG_FILE = "synt_config.json"
PLACEMENTS = ("physics", "stable")


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """What a dataset is made of (defaults: 640x480, 3-10 objects and 0-3 distractors per scene).

    Attributes:
        seed: dataset seed; scene k uses ``scene_rng(seed, k)``, its image j ``image_rng(seed, k, j)``.
        split: "train" (objects of the training split only) or "holdout" (held-out objects only).
        images_per_scene: camera views of each settled pile.
        resolution: (H, W) of the images.
        min_objects, max_objects: GT objects per scene (uniform).
        min_distractors, max_distractors: extra objects per scene without GT (they occlude).
        rgb_format: "png" or "jpg".
        depth_scale: mm per depth-PNG unit (0.1: 0.1 mm steps, depth up to 6.55 m; farther = 0).
        n_procedural: procedural objects in the catalogue (besides the 1000 pybullet random URDFs).
        holdout_fraction: share of catalogue keys held out.
        n_floors: textured floors in the pool.
        shadow_map_size: side of the light's shadow map in pixels.
        placement: "physics" (objects dropped into a pile with pybullet) or "stable" (no physics engine:
            stable poses of each hull, side by side; see :func:`.physics.place_stable`).
    """

    seed: int = 0
    split: str = "train"
    images_per_scene: int = 4
    resolution: tuple[int, int] = (480, 640)
    min_objects: int = 3
    max_objects: int = 10
    min_distractors: int = 0
    max_distractors: int = 3
    rgb_format: str = "png"
    depth_scale: float = 0.1
    n_procedural: int = 1000
    holdout_fraction: float = 0.1
    n_floors: int = 32
    shadow_map_size: int = 512
    placement: str = "physics"

    def __post_init__(self):
        object.__setattr__(self, "resolution", tuple(int(x) for x in self.resolution))
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if len(self.resolution) != 2 or min(self.resolution) < 16:
            raise ValueError(f"resolution must be (H, W) with H, W >= 16, got {self.resolution}")
        if self.images_per_scene < 1:
            raise ValueError(f"images_per_scene must be >= 1, got {self.images_per_scene}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}")
        if not 0 <= self.min_distractors <= self.max_distractors:
            raise ValueError(f"need 0 <= min_distractors <= max_distractors, got "
                             f"{self.min_distractors}, {self.max_distractors}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.rgb_format not in ("png", "jpg"):
            raise ValueError(f"rgb_format must be png or jpg, got {self.rgb_format!r}")
        if self.depth_scale <= 0 or self.n_floors < 1 or self.shadow_map_size < 16:
            raise ValueError("depth_scale must be > 0, n_floors >= 1, shadow_map_size >= 16")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["resolution"] = list(self.resolution)
        d["format_version"] = FORMAT_VERSION
        if self.placement == "physics":
            del d["placement"]   # datasets written before the option existed keep matching
        return d


def check_or_write_config(split_dir: Path, config: SyntheticConfig) -> None:
    """Write the config of a new dataset folder, or check that an existing one matches."""
    from megapose_core.training.synthetic.bop_scene import atomic_write_json

    path = Path(split_dir) / CONFIG_FILE
    wanted = config.to_dict()
    if path.is_file():
        with open(path) as f:
            found = json.load(f)
        diff = sorted(k for k in set(found) | set(wanted) if found.get(k) != wanted.get(k))
        if diff:
            details = ", ".join(f"{k}: {found.get(k)!r} on disk vs {wanted.get(k)!r} asked" for k in diff)
            raise ValueError(f"{path} was made with other options ({details}); use another --out or the same options")
        return
    atomic_write_json(path, wanted)
