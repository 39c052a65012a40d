"""Virtual-rig scenes: geometry + material -> ground truth, and rendering of any projector image.

A :class:`Scene` holds everything the simulator knows (the ground truth): the correspondence,
which pixels the projector lights, the per-pixel footprints (offset-major), the albedo (for
ambient light) and the global colour cross-talk. :func:`render` is docs/design.md's light-transport
operator plus the global effects a real rig adds::

    C = M_xtalk @ ( splat(F, P(pi(x))) + ambient * albedo )

with ``P`` the linear light the projector emits. The sensor model (noise, quantisation, mosaic)
is applied by the virtual camera (:mod:`sssjax.sim.sensor`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from sssjax import splat
from sssjax.sim import footprints, geometry, objects
from sssjax.sim.sensor import ProjectorResponse, SensorModel

TABLE_ALBEDO = (0.06, 0.06, 0.07)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Virtual-rig configuration (sizes in pixels; world units are camera px at the table)."""

    camera_shape: tuple[int, int] = (64, 64)
    projector_shape: tuple[int, int] = (64, 64)
    k: int = 16
    # Projector pixels per camera pixel at the table (|det d pi/dx|): < 1, the camera is finer,
    # as on the paper's rig (3000x3200 camera, 1080x1920 projector).
    projector_density: float = 0.25
    baseline: float = 0.2  # as a fraction of the table depth
    table_depth: float = 600.0
    object_size: float = 64.0  # object scale (height units) in world units
    object_fill: float = 1.0  # object grid covers this fraction of the camera's field
    grid: int = 256  # material grid resolution
    ambient: float = 0.01
    crosstalk: tuple[tuple[float, float, float], ...] = ((0.92, 0.06, 0.02), (0.05, 0.90, 0.05), (0.02, 0.08, 0.90))
    projector: ProjectorResponse = ProjectorResponse()
    sensor: SensorModel = SensorModel()
    psf_sigma: float = 0.6
    exposure_gain: float = 0.9  # irradiance of a white, fully lit, albedo-1 pixel
    # Subsurface light leaves only through the object's own surface: an object pixel's subsurface
    # kernel is cut where it would exit outside the silhouette dilated by one pixel (the direct
    # reflection's lens blur keeps its spill). Off by default: the kernels spill onto the table,
    # which makes the rim a soft ramp (docs/fidelity.md, "The light frames' demosaic").
    silhouette: bool = False
    # The light transport: each pixel's footprint made from its own material (False: by columns,
    # what the splat models; a pixel receives whatever its neighbours' footprints send it), or the
    # symmetric part of those kernels times each source's entering light (True: reciprocal, as
    # physical subsurface transport is; sssjax.sim.footprints.reciprocal, docs/fidelity.md "A
    # local refinement").
    reciprocal: bool = False

    def geometry(self) -> geometry.RigGeometry:
        h, w = self.camera_shape
        hp, wp = self.projector_shape
        f = self.table_depth  # 1 world unit = 1 camera px at the table
        fp = f * math.sqrt(self.projector_density)
        baseline = self.baseline * self.table_depth
        return geometry.RigGeometry(
            camera=geometry.Pinhole(h, w, f),
            projector=geometry.Pinhole(hp, wp, fp),
            baseline=baseline,
            yaw=math.atan2(baseline, self.table_depth),
            table_depth=self.table_depth,
        )


class Scene(NamedTuple):
    """Ground truth of one object view on the virtual rig."""

    footprints: jax.Array  # (K, K, H, W, 3) offset-major, per unit projector light
    correspondence: jax.Array  # (H, W, 2) x_p, y_p; NaN where the projector does not reach
    lit: jax.Array  # (H, W) bool: the projector reaches the pixel
    object_mask: jax.Array  # (H, W) bool: lit and on the object (not the table)
    jacobian: jax.Array  # (H, W) |det d pi / d x|
    albedo: jax.Array  # (H, W, 3)
    crosstalk: jax.Array  # (3, 3) camera = M @ scene radiance


def _sample_map(m: jax.Array, extent, x: jax.Array, y: jax.Array) -> jax.Array:
    if m.ndim == 3:
        return jnp.stack([geometry.sample_height(m[..., c], extent, x, y) for c in range(m.shape[-1])], -1)
    return geometry.sample_height(m, extent, x, y)


def _dilate(mask: jax.Array) -> jax.Array:
    """``(H, W)`` bool dilated by one pixel (3 x 3)."""
    p = jnp.pad(mask, 1)
    h, w = mask.shape
    return functools.reduce(jnp.logical_or, [p[i : i + h, j : j + w] for i in range(3) for j in range(3)])


def build_scene(key: jax.Array, preset: str, view: str, config: SimConfig) -> Scene:
    """Simulate one object view: geometry, correspondence, footprints (the ground truth)."""
    h, w = config.camera_shape
    half_x = 0.5 * w * config.object_fill
    half_y = 0.5 * h * config.object_fill
    extent = (-half_x, half_x, -half_y, half_y)
    gshape = (config.grid, max(8, int(round(config.grid * w / h))))
    mat = objects.make_material(key, preset, gshape, view=view, size=config.object_size * min(h, w) / 64.0)
    # Strong float32 leaves: presets build some maps weakly typed, and each mix of weak types
    # compiled its own _scene_of_material (the same numbers).
    mat = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), mat)
    return _scene_of_material(mat, extent, config)


# One compile per configuration: run eagerly, the ray casting and footprint model are a few hundred
# small XLA programs, each compiled at every first call (most of a smoke session's simulation time).
@functools.partial(jax.jit, static_argnums=(1, 2))
def _scene_of_material(mat: objects.Material, extent: tuple[float, ...], config: SimConfig) -> Scene:
    """The scene of a material's maps: geometry, correspondence and footprints (:func:`build_scene`)."""
    geo = config.geometry()
    hit = geometry.surface_hit(mat.height, extent, geo)
    jac = geometry.projector_jacobian_det(mat.height, extent, geo)
    px, py = hit.point[..., 0], hit.point[..., 1]
    obj = hit.on_object
    albedo = jnp.where(obj[..., None], _sample_map(mat.albedo, extent, px, py), jnp.asarray(TABLE_ALBEDO))
    scatter = jnp.where(obj, _sample_map(mat.scatter, extent, px, py), 0.0)
    length = jnp.where(obj[..., None], _sample_map(mat.length, extent, px, py), 1.0)
    # Orientation is an angle: interpolate its doubled-angle vector, not the angle itself.
    c2 = _sample_map(jnp.cos(2 * mat.theta), extent, px, py)
    s2 = _sample_map(jnp.sin(2 * mat.theta), extent, px, py)
    theta = 0.5 * jnp.arctan2(s2, c2)
    aspect = jnp.where(obj, _sample_map(mat.aspect, extent, px, py), 1.0)
    energy = jnp.where(hit.lit, jac, 0.0) * config.exposure_gain / config.projector_density
    exits = footprints.exit_mask(_dilate(obj), config.k) if config.silhouette else None
    # reciprocal: the kernels per unit entering light, made symmetric, then times it
    entering = jnp.ones_like(energy) if config.reciprocal else energy
    fp = footprints.footprints_offset_major(
        entering, albedo, scatter, length, theta, aspect, k=config.k, psf_sigma=config.psf_sigma, exits=exits
    )
    if config.reciprocal:
        fp = footprints.reciprocal(fp) * energy[None, None, :, :, None]
    corr = jnp.where(hit.lit[..., None], hit.correspondence, jnp.nan)
    return Scene(fp, corr, hit.lit, hit.lit & obj, jac, albedo, jnp.asarray(config.crosstalk, jnp.float32))


def render(scene: Scene, emitted: jax.Array, *, ambient: float) -> jax.Array:
    """Noiseless camera irradiance ``(P, H, W, 3)`` for emitted projector light ``(P, Hp, Wp, 3)``."""
    weights = splat.sample_projector(emitted, scene.correspondence, fill=0.0)
    img = splat.splat_offset_major(scene.footprints, weights)
    img = img + ambient * scene.albedo
    return img @ scene.crosstalk.T


def render_relit(scene: Scene, patterns: jax.Array) -> jax.Array:
    """The ideal relit image ``(P, H, W, 3)`` of linear patterns ``(P, Hp, Wp, 3)`` from the true
    footprints: ``splat(F, P(pi(x)))`` with no ambient, cross-talk or projector response. This is
    what relighting with perfect footprints must reproduce (before colour correction)."""
    weights = splat.sample_projector(patterns, scene.correspondence, fill=0.0)
    return splat.splat_offset_major(scene.footprints, weights)
