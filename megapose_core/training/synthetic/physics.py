"""Where the objects of a scene rest: a physics drop with pybullet, or stable poses without physics.

``drop_objects``: pybullet (DIRECT mode), objects fall on the z = 0 plane and settle into a pile.
``place_stable``: no physics engine (machines without pybullet, e.g. a GPU machine for one training
run): each object lies on the plane in one of the stable poses of its convex hull (trimesh), at a
random yaw and a free spot of a disc, objects side by side (no pile, no contact).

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


def place_stable(hulls: list[np.ndarray], rng: np.random.Generator, spawn_radius: float = 0.08,
                 tries: int = 60) -> tuple[np.ndarray, dict]:
    """Objects resting on the z = 0 plane in stable poses, side by side (no physics engine).

    Each object's pose is drawn from the stable poses of its convex hull (``trimesh.poses.compute_stable_poses``
    with its centre of mass, by their probabilities), turned by a random yaw; its footprint (the disc of
    its hull's x-y extent) is put at a random free spot of a disc that grows when the objects do not fit.

    Args:
        hulls: per object [K, 3] convex-hull points (object frame, metres).
        rng: the scene's random stream.

    Returns:
        ``T_world_object`` [N, 4, 4] float64 and stats ``{"disc_radius": ...}``.
    """
    import trimesh

    n = len(hulls)
    poses = np.tile(np.eye(4), (n, 1, 1))
    placed: list[tuple[np.ndarray, float]] = []
    disc = spawn_radius + 0.015 * n
    for i, points in enumerate(hulls):
        hull = trimesh.convex.convex_hull(np.asarray(points, np.float64))
        transforms, probs = trimesh.poses.compute_stable_poses(hull, n_samples=1)
        if len(transforms):
            p = np.asarray(probs, np.float64)
            T = np.asarray(transforms[int(rng.choice(len(transforms), p=p / p.sum()))], np.float64)
        else:   # flat or degenerate hulls: any orientation, resting on its lowest point
            T = np.eye(4)
        yaw = rng.uniform(0, 2 * np.pi)
        Rz = np.eye(4)
        Rz[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T = Rz @ T
        moved = np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
        centre_xy = 0.5 * (moved[:, :2].min(0) + moved[:, :2].max(0))
        footprint = float(np.linalg.norm(moved[:, :2] - centre_xy, axis=1).max())
        while True:
            for _ in range(tries):
                r, a = disc * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
                xy = np.array([r * np.cos(a), r * np.sin(a)])
                if all(np.linalg.norm(xy - q) >= footprint + f for q, f in placed):
                    break
            else:
                disc *= 1.25
                continue
            break
        placed.append((xy, footprint))
        T[:2, 3] += xy - centre_xy
        T[2, 3] -= moved[:, 2].min()
        poses[i] = T
    return poses, {"disc_radius": disc}
