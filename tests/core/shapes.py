"""Procedural test shapes: articulated "creatures" grown from a sphere, in classes and poses.

A creature is an icosphere whose surface is pushed out into limbs (smooth radial bumps along limb directions),
then articulated: each limb is bent at its mid-length joint by a rotation that fades in along the limb, which
is close to an isometry, so poses of one creature share their intrinsic geometry like real pose sets do. The
result is always one closed, connected, manifold mesh (the sphere's connectivity is never changed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from sparseshape.mesh import Mesh, clean_mesh


@dataclass(frozen=True)
class Limb:
    """One limb: its direction on the body (unit 3-vector), length and angular half-width (radians)."""

    direction: tuple[float, float, float]
    length: float
    width: float


# Three body plans that differ intrinsically (limb count, lengths, widths), not only in pose.
CREATURE_PLANS: dict[str, tuple[Limb, ...]] = {
    # four legs, a head, a tail
    "quadruped": (
        Limb((0.6, -0.75, 0.6), 1.1, 0.28),
        Limb((-0.6, -0.75, 0.6), 1.1, 0.28),
        Limb((0.6, -0.75, -0.6), 1.1, 0.28),
        Limb((-0.6, -0.75, -0.6), 1.1, 0.28),
        Limb((0.0, 0.5, 1.0), 0.7, 0.45),
        Limb((0.0, 0.3, -1.0), 1.6, 0.16),
    ),
    # two long arms, two legs, a big head
    "biped": (
        Limb((1.0, 0.15, 0.0), 1.8, 0.22),
        Limb((-1.0, 0.15, 0.0), 1.8, 0.22),
        Limb((0.35, -1.0, 0.0), 1.4, 0.3),
        Limb((-0.35, -1.0, 0.0), 1.4, 0.3),
        Limb((0.0, 1.0, 0.0), 0.6, 0.6),
    ),
    # a star of three long thick arms
    "tripod": (
        Limb((1.0, 0.0, 0.0), 1.6, 0.4),
        Limb((-0.5, 0.0, 0.866), 1.6, 0.4),
        Limb((-0.5, 0.0, -0.866), 1.6, 0.4),
    ),
}


def make_creature(
    plan: str | tuple[Limb, ...],
    pose_seed: int = 0,
    subdivisions: int = 3,
    bend: float = 0.6,
    scale: float = 1.0,
) -> Mesh:
    """One creature in one pose.

    Parameters
    ----------
    plan : str or tuple of Limb
        A key of ``CREATURE_PLANS`` or a custom body plan.
    pose_seed : int
        Seeds the pose: a bend angle (up to `bend` radians) and axis per limb, and a rigid rotation.
    subdivisions : int
        Icosphere subdivisions: 3 gives 642 vertices, 4 gives 2562.
    bend : float
        Largest joint angle, radians.
    scale : float
        Uniform scale of the result.

    Returns
    -------
    Mesh
        Closed, connected, manifold.
    """
    limbs = CREATURE_PLANS[plan] if isinstance(plan, str) else plan
    rng = np.random.default_rng(pose_seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    unit = np.asarray(sphere.vertices, dtype=np.float64)
    points = unit.copy()
    for limb in limbs:
        direction = np.asarray(limb.direction, dtype=np.float64)
        direction /= np.linalg.norm(direction)
        angle = np.arccos(np.clip(unit @ direction, -1.0, 1.0))
        inside = angle < limb.width
        # a rounded bump: the radial push falls smoothly to zero at the limb's rim
        profile = np.sqrt(np.clip(np.cos(0.5 * np.pi * np.minimum(angle / limb.width, 1.0)), 0.0, None)) * inside
        points = points + (limb.length * profile)[:, None] * unit
        points = _bend_limb(points, inside, direction, limb.length, bend * rng.uniform(-1, 1), rng)
    rotation = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    points = scale * points @ rotation.T
    return clean_mesh(points, np.asarray(sphere.faces))


def _bend_limb(
    points: np.ndarray,
    inside: np.ndarray,
    direction: np.ndarray,
    length: float,
    angle: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Rotate the limb's outer half about a joint axis perpendicular to it, fading in over the joint."""
    axis = np.cross(direction, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    joint_height = 1.0 + 0.45 * length
    height = points @ direction
    weight = np.clip((height - joint_height) / (0.25 * length) + 0.5, 0.0, 1.0) * inside
    joint = joint_height * direction
    result = points.copy()
    for i in np.flatnonzero(weight > 0):
        result[i] = joint + _rotate(points[i] - joint, axis, angle * weight[i])
    return result


def _rotate(vector: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    cos, sin = np.cos(angle), np.sin(angle)
    return vector * cos + np.cross(axis, vector) * sin + axis * (axis @ vector) * (1 - cos)


def make_creature_set(
    per_class: int = 3, subdivisions: int = 3, plans: tuple[str, ...] | None = None
) -> list[tuple[str, Mesh]]:
    """``per_class`` poses of each body plan as ``(class, mesh)`` pairs, class by class."""
    names = plans or tuple(CREATURE_PLANS)
    return [
        (name, make_creature(name, pose_seed=1000 * k + i, subdivisions=subdivisions))
        for k, name in enumerate(names)
        for i in range(per_class)
    ]


def make_creature_dataset(folder, per_class: int = 3, subdivisions: int = 3) -> None:
    """Write a creature set as an evaluation folder: ``labels.csv`` (file,class) and ``meshes/*.off``."""
    from pathlib import Path

    folder = Path(folder)
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    rows = ["file,class"]
    for index, (name, mesh) in enumerate(make_creature_set(per_class, subdivisions)):
        file = f"{name}-{index:02d}.off"
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(folder / "meshes" / file)
        rows.append(f"{file},{name}")
    (folder / "labels.csv").write_text("\n".join(rows) + "\n")
