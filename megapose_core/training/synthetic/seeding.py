"""Deterministic random streams: every random draw of the generator comes from one of these.

* ``scene_rng(seed, scene_id)``: objects, physics drop, floor, light of scene ``scene_id``;
* ``image_rng(seed, scene_id, im_id)``: camera, background and sensor effects of one image;
* ``object_rng(obj_id)``: geometry, size and appearance of catalogue object ``obj_id`` — independent
  of the dataset seed, so an ``obj_id`` is the same mesh in every dataset;
* ``floor_rng(seed, k)``: floor texture ``k`` of the dataset's floor pool.

Streams are NumPy ``default_rng(SeedSequence([...]))`` keyed by distinct salts, so a scene or an image
can be regenerated alone, in any order, with identical results.
"""
from __future__ import annotations

import hashlib

import numpy as np

_SCENE, _IMAGE, _OBJECT, _FLOOR = 0x5CE7E, 0x1AA6E, 0x0B1EC, 0xF1008


def scene_rng(seed: int, scene_id: int) -> np.random.Generator:
    return np.random.default_rng([_SCENE, int(seed), int(scene_id)])


def image_rng(seed: int, scene_id: int, im_id: int) -> np.random.Generator:
    return np.random.default_rng([_IMAGE, int(seed), int(scene_id), int(im_id)])


def object_rng(obj_id: int) -> np.random.Generator:
    return np.random.default_rng([_OBJECT, int(obj_id)])


def floor_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([_FLOOR, int(seed), int(index)])


def stable_unit_hash(key: str) -> float:
    """Deterministic number in [0, 1) from a string (sha256), the same on every machine and run."""
    digest = hashlib.sha256(key.encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "big") / 2.0 ** 64
