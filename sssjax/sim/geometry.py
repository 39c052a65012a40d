"""Virtual-rig geometry (pure JAX): a height field seen by a pinhole camera, lit by a pinhole
projector with a baseline.

World frame: the camera centre is the origin, looking along +z (x right, y down, like image
coordinates). The object stands on a table plane at depth ``table_depth``; its height field
``h(X, Y) >= 0`` (world units, sampled on a regular grid over ``extent``) raises the surface to
depth ``z = table_depth - h(X, Y)``. The projector sits at ``(baseline, 0, 0)``, rotated about the
y axis by ``yaw`` (radians, positive turns it towards -x, i.e. towards the scene centre).

For every camera pixel we cast its ray, find the first surface hit (marching + bisection), and
project the hit into the projector: that is the ground-truth correspondence. A pixel is lit
when the projector sees the hit point unoccluded (shadow ray marched through the height field)
and the projection falls inside the projector.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class Pinhole:
    """Pinhole intrinsics: focal length and principal point in pixels, image size."""

    height: int
    width: int
    focal: float
    cx: float | None = None
    cy: float | None = None

    @property
    def principal(self) -> tuple[float, float]:
        cx = (self.width - 1) / 2 if self.cx is None else self.cx
        cy = (self.height - 1) / 2 if self.cy is None else self.cy
        return cx, cy


@dataclasses.dataclass(frozen=True)
class RigGeometry:
    """Camera, projector and their relative pose (extrinsics: baseline and yaw)."""

    camera: Pinhole
    projector: Pinhole
    baseline: float = 120.0
    yaw: float = 0.2
    table_depth: float = 600.0


class SurfaceHit(NamedTuple):
    """Per-camera-pixel geometry ``(H, W, ...)``."""

    point: jax.Array  # (H, W, 3) world hit point
    normal: jax.Array  # (H, W, 3) unit normal facing the camera
    on_object: jax.Array  # (H, W) bool: hit the object (height > threshold), not the table
    correspondence: jax.Array  # (H, W, 2) x_p, y_p (not masked)
    lit: jax.Array  # (H, W) bool: inside the projector and not in its shadow
    cos_projector: jax.Array  # (H, W) cosine between normal and the direction to the projector


def _rotation_y(angle: float) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def sample_height(
    height: jax.Array, extent: tuple[float, float, float, float], x: jax.Array, y: jax.Array
) -> jax.Array:
    """Bilinear lookup of a height grid ``(Gy, Gx)`` covering ``extent = (x0, x1, y0, y1)``;
    zero (the table) outside."""
    x0, x1, y0, y1 = extent
    gy, gx = height.shape
    u = (x - x0) / (x1 - x0) * (gx - 1)
    v = (y - y0) / (y1 - y0) * (gy - 1)
    inside = (u >= 0) & (u <= gx - 1) & (v >= 0) & (v <= gy - 1)
    val = jax.scipy.ndimage.map_coordinates(height, [v, u], order=1, mode="nearest")
    return jnp.where(inside, val, 0.0)


def _project(points: jax.Array, geo: RigGeometry) -> tuple[jax.Array, jax.Array]:
    """World points ``(..., 3)`` -> projector pixel coordinates ``(..., 2)`` and depth ``(...)``."""
    rot = _rotation_y(geo.yaw)
    origin = jnp.array([geo.baseline, 0.0, 0.0])
    local = (points - origin) @ rot.T
    cx, cy = geo.projector.principal
    z = local[..., 2]
    xp = geo.projector.focal * local[..., 0] / z + cx
    yp = geo.projector.focal * local[..., 1] / z + cy
    return jnp.stack([xp, yp], axis=-1), z


def camera_rays(cam: Pinhole, *, offset: tuple[float, float] = (0.0, 0.0)) -> jax.Array:
    """Unnormalised ray directions ``(H, W, 3)`` with z = 1 through pixel centres (+ offset)."""
    cx, cy = cam.principal
    v, u = jnp.meshgrid(
        jnp.arange(cam.height, dtype=jnp.float32) + offset[0],
        jnp.arange(cam.width, dtype=jnp.float32) + offset[1],
        indexing="ij",
    )
    return jnp.stack([(u - cx) / cam.focal, (v - cy) / cam.focal, jnp.ones_like(u)], axis=-1)


def intersect(
    height: jax.Array, extent, rays: jax.Array, *, table_depth: float, h_max: float, steps: int = 96, refine: int = 24
) -> jax.Array:
    """Depth t of the first hit of rays ``(..., 3)`` (z = 1) with ``z = table_depth - h``.

    March ``steps`` samples over ``[table_depth - h_max, table_depth]``, take the first sign change
    of ``f(t) = t - (table_depth - h(t d))``, then bisect ``refine`` times. Returns ``(...)``.
    """

    def f(t):
        p = rays * t[..., None]
        return t - (table_depth - sample_height(height, extent, p[..., 0], p[..., 1]))

    ts = jnp.linspace(table_depth - h_max - 1e-3, table_depth + 1e-3, steps)
    vals = jax.vmap(lambda t: f(jnp.full(rays.shape[:-1], t)))(ts)  # (S, ...)
    crossed = vals >= 0
    first = jnp.argmax(crossed, axis=0)
    hi = ts[first]
    lo = ts[jnp.maximum(first - 1, 0)]

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = f(mid) >= 0
        return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

    lo, hi = jax.lax.fori_loop(0, refine, body, (lo, hi))
    return 0.5 * (lo + hi)


def surface_hit(
    height: jax.Array, extent, geo: RigGeometry, *, object_threshold: float = 0.5, shadow_steps: int = 64
) -> SurfaceHit:
    """Cast every camera pixel's ray into the height field; see the module docstring."""
    h_max = jnp.max(height) + 1.0
    rays = camera_rays(geo.camera)
    t = intersect(height, extent, rays, table_depth=geo.table_depth, h_max=h_max)
    point = rays * t[..., None]
    # Normal from the height gradient (central differences in world units).
    eps = 0.25
    hx = (
        sample_height(height, extent, point[..., 0] + eps, point[..., 1])
        - sample_height(height, extent, point[..., 0] - eps, point[..., 1])
    ) / (2 * eps)
    hy = (
        sample_height(height, extent, point[..., 0], point[..., 1] + eps)
        - sample_height(height, extent, point[..., 0], point[..., 1] - eps)
    ) / (2 * eps)
    normal = -jnp.stack([hx, hy, jnp.ones_like(hx)], axis=-1)  # faces the camera (-z)
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    on_object = sample_height(height, extent, point[..., 0], point[..., 1]) > object_threshold
    corr, zp = _project(point, geo)
    hp, wp = geo.projector.height, geo.projector.width
    inside = (
        (corr[..., 0] >= -0.5)
        & (corr[..., 0] < wp - 0.5)
        & (corr[..., 1] >= -0.5)
        & (corr[..., 1] < hp - 0.5)
        & (zp > 0)
    )
    # Shadow ray towards the projector centre: occluded if any sample lies below the surface.
    origin = jnp.array([geo.baseline, 0.0, 0.0])
    to_proj = origin - point
    dist = jnp.linalg.norm(to_proj, axis=-1)
    light = to_proj / dist[..., None]
    # Only the part of the ray within the height range can be occluded.
    s_max = jnp.minimum(dist, h_max / jnp.maximum(-light[..., 2], 1e-3))
    fractions = jnp.linspace(0.0, 1.0, shadow_steps + 1)[1:]

    def occluded(frac):
        s = 1.0 + frac * s_max  # start one unit off the surface to avoid self-shadowing
        q = point + light * s[..., None]
        surface_z = geo.table_depth - sample_height(height, extent, q[..., 0], q[..., 1])
        return q[..., 2] > surface_z + 0.05

    shadow = jnp.any(jax.vmap(occluded)(fractions), axis=0)
    cos_p = jnp.sum(normal * light, axis=-1)
    lit = inside & ~shadow & (cos_p > 0.02)
    return SurfaceHit(point, normal, on_object, corr, lit, cos_p)


def projector_jacobian_det(height: jax.Array, extent, geo: RigGeometry) -> jax.Array:
    """``|det d pi / d x|`` per camera pixel ``(H, W)`` from rays cast half a pixel either side.

    Projector pixels per camera pixel: the share of a projector pixel's light that falls on a
    camera pixel is its inverse (docs/design.md, ground-truth footprints). Evaluated on the pixel's
    own surface (not across a depth edge): each offset ray intersects the height field locally.
    """
    h_max = jnp.max(height) + 1.0

    def corr_at(dy, dx):
        rays = camera_rays(geo.camera, offset=(dy, dx))
        t = intersect(height, extent, rays, table_depth=geo.table_depth, h_max=h_max)
        return _project(rays * t[..., None], geo)[0]

    d_dx = corr_at(0.0, 0.5) - corr_at(0.0, -0.5)
    d_dy = corr_at(0.5, 0.0) - corr_at(-0.5, 0.0)
    det = jnp.abs(d_dx[..., 0] * d_dy[..., 1] - d_dx[..., 1] * d_dy[..., 0])
    # Across a depth edge the half-pixel rays land on different surfaces; cap such outliers.
    return jnp.clip(det, 0.0, 8.0)
