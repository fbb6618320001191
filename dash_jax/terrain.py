"""Terrain for the foot: a flat ground plus raised axis-aligned boxes (steps, platforms).

Everything the contact model needs goes through `signed_distance(terrain, p)`, which
returns the signed distance phi [m] of the point p (3,) [world] to the nearest surface
(negative inside) and that surface's outward unit normal. The number of boxes is static
(the array shapes); unused slots are switched off by `box_active = 0`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Terrain:
    """ground_height: scalar [m]; box_center (K, 3) [m]; box_half_size (K, 3) [m];
    box_active (K,) 1.0 / 0.0."""

    ground_height: jnp.ndarray
    box_center: jnp.ndarray
    box_half_size: jnp.ndarray
    box_active: jnp.ndarray


def flat(height: float = 0.0, max_boxes: int = 1) -> Terrain:
    """Flat ground at `height`, with `max_boxes` inactive box slots (to keep shapes)."""
    if max_boxes < 1:
        raise ValueError(f"max_boxes must be >= 1 (a static slot), got {max_boxes!r}")
    return Terrain(np.asarray(height, float), np.zeros((max_boxes, 3)),
                   np.full((max_boxes, 3), 0.5), np.zeros(max_boxes))


def with_boxes(boxes, height: float = 0.0) -> Terrain:
    """Ground plus boxes given as [(center (3,), half_size (3,)), ...]."""
    if len(boxes) == 0:
        return flat(height)
    centers = np.asarray([b[0] for b in boxes], float)
    halves = np.asarray([b[1] for b in boxes], float)
    if np.any(halves <= 0):
        raise ValueError(f"box half sizes must be positive, got {halves.tolist()}")
    return Terrain(np.asarray(height, float), centers, halves, np.ones(len(boxes)))


def _box_sdf(center, half, p):
    d = jnp.abs(p - center) - half
    outside = jnp.sqrt(jnp.sum(jnp.maximum(d, 0.0) ** 2) + 1e-30)
    outside = jnp.where(jnp.all(d <= 0.0), 0.0, outside)
    inside = jnp.minimum(jnp.max(d), 0.0)
    return outside + inside


def signed_distance(terrain: Terrain, p):
    """(phi, normal (3,)) of the nearest terrain surface to the world point p (3,)."""
    centers = jnp.asarray(terrain.box_center, p.dtype)
    halves = jnp.asarray(terrain.box_half_size, p.dtype)
    ground = p[2] - terrain.ground_height
    boxes = jax.vmap(_box_sdf, (0, 0, None))(centers, halves, p)
    boxes = jnp.where(terrain.box_active > 0, boxes, jnp.inf)
    k = jnp.argmin(boxes)
    phi_box = boxes[k]
    use_box = phi_box < ground
    n_box = jax.grad(_box_sdf, argnums=2)(centers[k], halves[k], p)
    n_box = n_box / jnp.maximum(jnp.linalg.norm(n_box), 1e-12)
    n_ground = jnp.array([0.0, 0.0, 1.0], dtype=p.dtype)
    phi = jnp.where(use_box, phi_box, ground)
    normal = jnp.where(use_box, n_box, n_ground)
    return phi, normal

