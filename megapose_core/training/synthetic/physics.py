"""Physics drop with pybullet (DIRECT mode): objects fall on the z = 0 plane and settle into a pile.

Collision shapes are the convex hulls of each object's points (``GEOM_MESH`` from vertices, which
pybullet turns into a convex hull): concave objects therefore rest on their hull, never interpenetrate
but may leave gaps in concavities. Each call uses its own physics client (connect → simulate →
disconnect) with ``deterministicOverlappingPairs``, so the result depends only on its inputs.
World frame: z up, the floor is z = 0, metres.
"""
from __future__ import annotations

import dataclasses

import numpy as np

TIME_STEP = 1.0 / 240.0
DENSITY = 400.0            # kg / m^3 of the hull volume
MIN_MASS = 0.01


@dataclasses.dataclass(frozen=True)
class DropSettings:
    max_steps: int = 720            # 3 s of simulated time at most
    check_every: int = 60
    rest_linear: float = 0.01       # m/s: an object is at rest below this speed ...
    rest_angular: float = 0.2       # ... and this rad/s
    spawn_radius: float = 0.08      # m, plus 0.015 m per object
    lateral_friction: tuple[float, float] = (0.4, 1.0)


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """Uniform random unit quaternion (x, y, z, w), pybullet order."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def drop_objects(collision_points: list[np.ndarray], radii: list[float], rng: np.random.Generator,
                 settings: DropSettings = DropSettings()) -> tuple[np.ndarray, dict]:
    """Drop objects one above the other over a disc and let them settle.

    Args:
        collision_points: per object [K, 3] points (object frame, metres) of its convex collision hull.
        radii: per object bounding radius (metres), used to space the spawn heights.
        rng: the scene's random stream (spawn poses, friction).

    Returns:
        ``T_world_object`` [N, 4, 4] float64 rest poses and stats ``{"steps": ..., "at_rest": bool}``.
    """
    import pybullet as pb

    n = len(collision_points)
    client = pb.connect(pb.DIRECT)
    try:
        kw = {"physicsClientId": client}
        pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1, fixedTimeStep=TIME_STEP, **kw)
        pb.setGravity(0, 0, -9.81, **kw)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, **kw)
        floor = pb.createMultiBody(0, plane, **kw)
        pb.changeDynamics(floor, -1, lateralFriction=0.8, restitution=0.1, **kw)
        spawn_radius = settings.spawn_radius + 0.015 * n
        bodies, height = [], 0.0
        for points, radius in zip(collision_points, radii):
            shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=np.asarray(points, np.float64).tolist(), **kw)
            volume = _hull_volume(points)
            r, a = spawn_radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            height += radius * 1.05
            position = [r * np.cos(a), r * np.sin(a), height]
            height += radius * 1.05
            body = pb.createMultiBody(max(MIN_MASS, DENSITY * volume), shape, basePosition=position,
                                      baseOrientation=random_quaternion(rng).tolist(), **kw)
            pb.changeDynamics(body, -1, lateralFriction=float(rng.uniform(*settings.lateral_friction)),
                              rollingFriction=0.002, spinningFriction=0.002, restitution=0.1,
                              linearDamping=0.1, angularDamping=0.3, **kw)
            bodies.append(body)
        steps, at_rest = 0, False
        while steps < settings.max_steps:
            for _ in range(settings.check_every):
                pb.stepSimulation(**kw)
            steps += settings.check_every
            speeds = [pb.getBaseVelocity(b, **kw) for b in bodies]
            if all(np.linalg.norm(v) < settings.rest_linear and np.linalg.norm(w) < settings.rest_angular
                   for v, w in speeds):
                at_rest = True
                break
        poses = np.zeros((n, 4, 4))
        for i, body in enumerate(bodies):
            position, quaternion = pb.getBasePositionAndOrientation(body, **kw)
            poses[i, :3, :3] = np.asarray(pb.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
            poses[i, :3, 3] = position
            poses[i, 3, 3] = 1.0
    finally:
        pb.disconnect(client)
    return poses, {"steps": steps, "at_rest": at_rest}


def _hull_volume(points: np.ndarray) -> float:
    import trimesh
    try:
        return float(trimesh.convex.convex_hull(np.asarray(points)).volume)
    except Exception:  # flat point sets
        ext = np.ptp(np.asarray(points), axis=0)
        return float(np.prod(np.maximum(ext, 1e-3)))
