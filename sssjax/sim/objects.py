"""Object presets of the virtual rig: shapes and subsurface-scattering materials from a seed.

Every preset is a function ``(key, grid_shape, *, view) -> Material`` of maps on a regular grid
over the camera's field at the table (world units are camera pixels at the table depth, so
scattering lengths are in camera px). Views ``front`` and ``back`` use different geometry and
texture seeds (and, where it makes sense, a different pose of the shape).

Materials follow docs/design.md's footprint model: per point an albedo (RGB), the fraction of the
entering light that scatters below the surface, a per-channel scattering length, and an
anisotropy (orientation and aspect ratio of the kernel).

| preset  | shape                               | material                                        |
|---------|-------------------------------------|-------------------------------------------------|
| soap    | rounded bar with an imprint          | smooth colour patches, wide scattering          |
| soap2   | oval bar, other imprint and colours  | a different soap, for the unseen-object test    |
| orange  | sphere with a bumpy peel             | red-shifted scattering (red travels furthest)   |
| leaf    | thin curved sheet                    | veins; strong anisotropy along the veins        |
| marble  | veined slab                          | grey-white veins, moderate anisotropy           |
| printed | gear-like 3D-printed shape, steps    | uniform plastic, short scattering               |
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

VIEWS = ("front", "back")


class Material(NamedTuple):
    """Maps on the object grid ``(Gy, Gx[, 3])``; world extent is carried by the scene."""

    height: jax.Array  # (Gy, Gx) world units above the table, 0 = table
    albedo: jax.Array  # (Gy, Gx, 3) in [0, 1]
    scatter: jax.Array  # (Gy, Gx) fraction of light that scatters below the surface
    length: jax.Array  # (Gy, Gx, 3) scattering length per channel, camera px
    theta: jax.Array  # (Gy, Gx) kernel orientation, radians
    aspect: jax.Array  # (Gy, Gx) kernel aspect ratio >= 1


def grid(shape: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """Normalised coordinates ``(y, x)`` in [-1, 1] over the grid."""
    gy, gx = shape
    y, x = jnp.meshgrid(jnp.linspace(-1.0, 1.0, gy), jnp.linspace(-1.0, 1.0, gx), indexing="ij")
    return y, x


def smooth_noise(
    key: jax.Array, shape: tuple[int, int], *, frequency: float, octaves: int = 3, waves: int = 8
) -> jax.Array:
    """A smooth random field ``(Gy, Gx)`` of zero mean and unit-ish amplitude: sums of random
    plane waves at ``frequency`` (cycles over the grid) and its octaves."""
    y, x = grid(shape)
    total = jnp.zeros(shape)
    amp = 1.0
    for o in range(octaves):
        k1, k2, k3, key = jax.random.split(key, 4)
        ang = jax.random.uniform(k1, (waves,), maxval=2 * math.pi)
        phase = jax.random.uniform(k2, (waves,), maxval=2 * math.pi)
        f = frequency * (2.0**o) * jax.random.uniform(k3, (waves,), minval=0.7, maxval=1.3)
        arg = (jnp.cos(ang)[:, None, None] * x + jnp.sin(ang)[:, None, None] * y) * math.pi * f[:, None, None]
        total = total + amp * jnp.sum(jnp.cos(arg + phase[:, None, None]), axis=0) / math.sqrt(waves)
        amp *= 0.5
    return total


def _smoothstep(e0, e1, v):
    t = jnp.clip((v - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _patches(key, shape, palette, *, frequency=1.5, softness=0.15):
    """Smoothly blended colour patches ``(Gy, Gx, 3)`` from a palette ``(P, 3)``."""
    n = palette.shape[0]
    fields = jnp.stack([smooth_noise(k, shape, frequency=frequency, octaves=2) for k in jax.random.split(key, n)])
    weights = jax.nn.softmax(fields / softness, axis=0)
    return jnp.einsum("pyx,pc->yxc", weights, palette)


def _view_key(key, view):
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    return jax.random.fold_in(key, VIEWS.index(view))


def _rounded_box(y, x, *, half_x, half_y, radius, height):
    qx = jnp.abs(x) - half_x + radius
    qy = jnp.abs(y) - half_y + radius
    outside = jnp.sqrt(jnp.maximum(qx, 0) ** 2 + jnp.maximum(qy, 0) ** 2) + jnp.minimum(jnp.maximum(qx, qy), 0)
    # Dome-like profile: full height inside, rounding off over `radius`.
    t = jnp.clip(-outside / radius, 0.0, 1.0)
    return height * jnp.sqrt(1 - (1 - t) ** 2)


def _rotate(y, x, angle):
    c, s = math.cos(angle), math.sin(angle)
    return c * y - s * x, s * y + c * x


def soap(
    key: jax.Array, shape: tuple[int, int], *, view: str = "front", size: float = 64.0, variant: int = 0
) -> Material:
    """A bar of soap with an imprint, smooth colour patches, wide scattering."""
    k = _view_key(jax.random.fold_in(key, 11 + variant), view)
    kg, kc, kl, kt, kn = jax.random.split(k, 5)
    y, x = grid(shape)
    angle = float(jax.random.uniform(kg, minval=-0.5, maxval=0.5))
    ry, rx = _rotate(y, x, angle)
    if variant == 0:
        h = _rounded_box(ry, rx, half_x=0.8, half_y=0.55, radius=0.25, height=0.22 * size)
        imprint = jnp.exp(-(((jnp.sqrt((rx / 0.4) ** 2 + (ry / 0.2) ** 2) - 1.0) / 0.12) ** 2))
        palette = jnp.array([[0.85, 0.55, 0.65], [0.95, 0.85, 0.6], [0.6, 0.8, 0.9]])
        base_len, aspect = 4.0, 1.2
    else:  # soap2: oval bar, letter-like grooves, other colours
        r = jnp.sqrt((rx / 0.85) ** 2 + (ry / 0.58) ** 2)
        h = 0.2 * size * jnp.sqrt(jnp.clip(1 - r**4, 0, 1))
        imprint = jnp.exp(-(((jnp.sin(rx * 14.0) * (jnp.abs(ry) < 0.12)) / 0.5) ** 2)) * (jnp.abs(rx) < 0.35)
        palette = jnp.array([[0.6, 0.85, 0.6], [0.9, 0.9, 0.8], [0.8, 0.7, 0.95]])
        base_len, aspect = 3.2, 1.4
    h = jnp.where(h > 0, h - 0.04 * size * imprint * (h > 0.5 * h.max()), h)
    albedo = _patches(kc, shape, palette)
    albedo = albedo * (1 - 0.15 * imprint)[..., None]
    n = smooth_noise(kl, shape, frequency=1.0, octaves=2)
    length = base_len * (1 + 0.2 * n)[..., None] * jnp.array([1.3, 1.0, 0.8])
    theta = 0.6 * smooth_noise(kt, shape, frequency=0.6, octaves=1) + angle
    return Material(
        h,
        albedo,
        jnp.full(shape, 0.75),
        length,
        theta,
        jnp.full(shape, aspect) + 0.2 * jnp.abs(smooth_noise(kn, shape, frequency=1.0, octaves=1)),
    )


def soap2(key: jax.Array, shape: tuple[int, int], *, view: str = "front", size: float = 64.0) -> Material:
    """Another soap (different shape, imprint and colours): the unseen-object test."""
    return soap(key, shape, view=view, size=size, variant=1)


def orange(key: jax.Array, shape: tuple[int, int], *, view: str = "front", size: float = 64.0) -> Material:
    """A sphere with a bumpy peel; red-shifted scattering (red travels much further)."""
    k = _view_key(jax.random.fold_in(key, 23), view)
    kb, kc, kl = jax.random.split(k, 3)
    y, x = grid(shape)
    r2 = (x / 0.72) ** 2 + (y / 0.72) ** 2
    bumps = smooth_noise(kb, shape, frequency=9.0, octaves=2)
    h = 0.6 * size * jnp.sqrt(jnp.clip(1 - r2, 0, 1)) * (1 + 0.02 * bumps) * (r2 < 1)
    tint = 0.05 * smooth_noise(kc, shape, frequency=2.0, octaves=2)
    albedo = jnp.stack([0.95 + tint, 0.5 + tint, 0.12 + 0.5 * tint], axis=-1)
    albedo = albedo * (1 - 0.08 * jnp.clip(bumps, 0, None))[..., None]
    n = smooth_noise(kl, shape, frequency=1.0, octaves=1)
    length = (3.0 * (1 + 0.15 * n))[..., None] * jnp.array([2.0, 1.0, 0.6])
    theta = jnp.arctan2(y, x) + 0.5 * math.pi  # mild elongation along the peel's latitude
    return Material(h, jnp.clip(albedo, 0, 1), jnp.full(shape, 0.6), length, theta, jnp.full(shape, 1.3))


def leaf(key: jax.Array, shape: tuple[int, int], *, view: str = "front", size: float = 64.0) -> Material:
    """A thin curved sheet with veins; strong anisotropy along the veins."""
    k = _view_key(jax.random.fold_in(key, 37), view)
    kg, kc, kv = jax.random.split(k, 3)
    y, x = grid(shape)
    angle = float(jax.random.uniform(kg, minval=-0.6, maxval=0.6))
    ry, rx = _rotate(y, x, angle)
    outline = (rx / 0.8) ** 2 + (ry / (0.45 * (1 - 0.6 * (rx / 0.8) ** 2) + 1e-3)) ** 2
    inside = (outline < 1) & (jnp.abs(rx) < 0.8)
    h = jnp.where(inside, 0.05 * size + 0.12 * size * (1 - ry**2 / 0.25), 0.0)
    h = jnp.clip(h, 0, None) * inside
    # Veins: the midrib along x and side veins at +-50 degrees from it.
    side_dir = jnp.sign(ry) * 0.9
    vein_phase = (rx - side_dir * jnp.abs(ry)) * 18.0 + 0.8 * smooth_noise(kv, shape, frequency=1.5, octaves=1)
    side = jnp.exp(-((jnp.sin(vein_phase) / 0.18) ** 2))
    mid = jnp.exp(-((ry / 0.025) ** 2))
    vein = jnp.clip(side + mid, 0, 1)
    base = jnp.array([0.25, 0.6, 0.15]) + 0.05 * smooth_noise(kc, shape, frequency=2.0)[..., None]
    albedo = base * (1 - 0.35 * vein)[..., None] + vein[..., None] * jnp.array([0.12, 0.2, 0.03])
    theta_side = angle + jnp.where(ry >= 0, -1.0, 1.0) * math.atan2(1.0, 0.9)
    theta = jnp.where(mid > side, angle, theta_side)
    aspect = 1.5 + 2.5 * vein
    length = jnp.full(shape + (3,), 2.5) * jnp.array([1.2, 1.0, 0.9])
    return Material(h, jnp.clip(albedo, 0, 1), jnp.full(shape, 0.7), length, theta, aspect)


def marble(key: jax.Array, shape: tuple[int, int], *, view: str = "front", size: float = 64.0) -> Material:
    """A veined marble slab."""
    k = _view_key(jax.random.fold_in(key, 41), view)
    kg, kv, kl = jax.random.split(k, 3)
    y, x = grid(shape)
    angle = float(jax.random.uniform(kg, minval=-0.3, maxval=0.3))
    ry, rx = _rotate(y, x, angle)
    h = _rounded_box(ry, rx, half_x=0.75, half_y=0.6, radius=0.05, height=0.12 * size)
    turb = smooth_noise(kv, shape, frequency=2.0, octaves=3)
    vein_arg = 6.0 * (rx + 0.6 * ry) + 2.5 * turb
    vein = jnp.exp(-((jnp.sin(vein_arg) / 0.25) ** 2))
    albedo = jnp.array([0.9, 0.9, 0.88]) * (1 - 0.55 * vein)[..., None]
    # Kernel elongates along the veins' direction (perpendicular to the gradient of vein_arg).
    gy, gx = jnp.gradient(vein_arg)
    theta = jnp.arctan2(gy, gx) + 0.5 * math.pi
    length = (4.0 * (1 + 0.2 * smooth_noise(kl, shape, frequency=1.0)))[..., None] * jnp.array([1.1, 1.0, 0.95])
    return Material(h, albedo, jnp.full(shape, 0.8), length, theta, 1.2 + 1.3 * vein)


def printed(key: jax.Array, shape: tuple[int, int], *, view: str = "front", size: float = 64.0) -> Material:
    """A geometrically complex 3D-printed-like shape: a gear with a stepped hub and holes."""
    k = _view_key(jax.random.fold_in(key, 53), view)
    kg, kc = jax.random.split(k)
    y, x = grid(shape)
    teeth = int(jax.random.randint(kg, (), 7, 11))
    r = jnp.sqrt(x**2 + y**2)
    a = jnp.arctan2(y, x)
    rim = 0.62 + 0.08 * jnp.sign(jnp.sin(teeth * a))
    h = jnp.where(r < rim, 0.15 * size, 0.0)
    h = jnp.where(r < 0.35, 0.3 * size, h)  # stepped hub
    h = jnp.where(r < 0.12, 0.0, h)  # axle hole
    holes = jnp.zeros_like(r, dtype=bool)
    for i in range(5):
        cx, cy = 0.47 * math.cos(2 * math.pi * i / 5), 0.47 * math.sin(2 * math.pi * i / 5)
        holes |= (x - cx) ** 2 + (y - cy) ** 2 < 0.07**2
    h = jnp.where(holes, 0.0, h)
    albedo = jnp.broadcast_to(jnp.array([0.9, 0.85, 0.5]), shape + (3,))
    albedo = albedo * (1 + 0.03 * smooth_noise(kc, shape, frequency=4.0))[..., None]
    layer = 0.5 + 0.5 * jnp.cos(y * 60.0)  # print layers: faint striation
    albedo = albedo * (1 - 0.05 * layer)[..., None]
    length = jnp.broadcast_to(jnp.array([2.2, 2.0, 1.8]), shape + (3,))
    return Material(h, jnp.clip(albedo, 0, 1), jnp.full(shape, 0.55), length, jnp.zeros(shape), jnp.full(shape, 1.6))


PRESETS: dict[str, Callable[..., Material]] = {
    "soap": soap,
    "soap2": soap2,
    "orange": orange,
    "leaf": leaf,
    "marble": marble,
    "printed": printed,
}


def make_material(
    key: jax.Array, name: str, shape: tuple[int, int], *, view: str = "front", size: float = 64.0
) -> Material:
    """The named preset's maps on a ``shape`` grid (``size``: object scale in world units)."""
    if name not in PRESETS:
        raise ValueError(f"unknown object preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name](key, shape, view=view, size=size)
