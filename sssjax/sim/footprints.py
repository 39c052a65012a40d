"""Ground-truth scattering footprints of the virtual rig (pure JAX).

Each camera pixel x gets a ``(K, K, 3)`` footprint (docs/design.md, "Light transport and
footprints"), built in the offset-major layout ``(K, K, H, W, 3)`` that :mod:`sssjax.splat`
reads fastest:

    F_x,c(d) = E_x a_x,c [ (1 - s_x) psf(d) + s_x k_x,c(d) ]

- ``E_x = |det d pi / d x|``: projector pixels per camera pixel, i.e. the light entering x's
  surface patch per unit projector radiance (0 where the projector does not reach x).
- ``a`` the albedo, ``s`` the subsurface fraction.
- ``psf`` a sharp isotropic Gaussian (sigma ``psf_sigma`` px): the direct reflection.
- ``k_c`` the subsurface kernel, anisotropic and colour dependent: ``exp(-rho)`` with
  ``rho = sqrt((u / l_u)^2 + (v / l_v)^2)``, ``(u, v)`` the offset rotated by theta,
  ``l_u = l_c sqrt(aspect)``, ``l_v = l_c / sqrt(aspect)``; an exponential (dipole-like) falloff
  with a long tail.

Both kernels are normalised over the tile, so a footprint's per-channel sum is ``E a`` exactly:
the light that enters leaves inside the tile (energy is conserved by construction).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def offsets(k: int) -> tuple[jax.Array, jax.Array]:
    """Tile offsets ``(dy, dx)`` each ``(K, K)``, centre ``K // 2`` at 0."""
    d = jnp.arange(k, dtype=jnp.float32) - (k // 2)
    return jnp.meshgrid(d, d, indexing="ij")


def footprints_offset_major(
    energy: jax.Array,
    albedo: jax.Array,
    scatter: jax.Array,
    length: jax.Array,
    theta: jax.Array,
    aspect: jax.Array,
    *,
    k: int,
    psf_sigma: float = 0.6,
    exits: jax.Array | None = None,
) -> jax.Array:
    """Footprints ``(K, K, H, W, 3)`` from per-pixel parameters.

    Args:
      energy: ``(H, W)`` entering light E (0 = unlit).
      albedo: ``(H, W, 3)``.
      scatter: ``(H, W)`` subsurface fraction in [0, 1].
      length: ``(H, W, 3)`` scattering length per channel in camera px (> 0).
      theta: ``(H, W)`` orientation (radians) of the kernel's long axis, from the +x axis.
      aspect: ``(H, W)`` long/short axis ratio >= 1.
      k: tile size K.
      exits: optional ``(K, K, H, W)`` bool, where each pixel's subsurface light may leave
        (:func:`exit_mask`); the kernel is cut elsewhere, after its normalisation over the tile,
        so the cut light is lost (it leaves through surfaces the camera does not see).
    """
    dy, dx = offsets(k)
    dy = dy[:, :, None, None, None]
    dx = dx[:, :, None, None, None]
    c = jnp.cos(theta)[None, None, :, :, None]
    s = jnp.sin(theta)[None, None, :, :, None]
    u = c * dx + s * dy
    v = -s * dx + c * dy
    root = jnp.sqrt(jnp.maximum(aspect, 1.0))[None, None, :, :, None]
    lc = jnp.maximum(length, 1e-3)[None, None]
    rho = jnp.sqrt((u / (lc * root)) ** 2 + (v * root / lc) ** 2)
    kern = jnp.exp(-rho)
    kern = kern / jnp.sum(kern, axis=(0, 1), keepdims=True)
    if exits is not None:
        kern = kern * exits[..., None].astype(kern.dtype)
    psf = jnp.exp(-(dx**2 + dy**2) / (2 * psf_sigma**2))
    psf = psf / jnp.sum(psf, axis=(0, 1), keepdims=True)
    frac = scatter[None, None, :, :, None]
    weight = (energy[..., None] * albedo)[None, None]
    return (weight * ((1 - frac) * psf + frac * kern)).astype(jnp.float32)


def exit_mask(allowed: jax.Array, k: int) -> jax.Array:
    """``(K, K, H, W)`` bool: whether pixel ``x``'s offset ``d`` lands on an ``allowed (H, W)``
    pixel (``allowed[x + d]``; False past the image)."""
    h, w = allowed.shape
    p = jnp.pad(allowed, k)
    d = [int(v) + k for v in range(-(k // 2), k - k // 2)]
    return jnp.stack([jnp.stack([p[i : i + h, j : j + w] for j in d]) for i in d])


def reciprocal(kernels_om: jax.Array) -> jax.Array:
    """The symmetric part ``(S + S^T) / 2`` of the transport ``S[y, x] = kernels[y - x + K//2][x]``
    of offset-major kernels ``(K, K, H, W, C)`` (each pixel's light per unit entering light), as
    offset-major kernels: ``S^T``'s kernel of ``x`` at offset ``t`` is ``kernels[2 (K//2) - t][x +
    t - K//2]``, the light ``x`` receives from ``x + t - K//2``, and zero past the image. Physical
    subsurface transport is reciprocal (Helmholtz; docs/fidelity.md, "A local refinement"):
    multiplied by each source's entering light, ``S`` is the transport of a reciprocal medium. For
    an even ``K`` the tile's offsets ``-K/2 .. K/2 - 1`` are not symmetric: the result's offset
    ``-K/2`` (row and column 0 of the tile) is zero, so it stays exactly symmetric."""
    k, _, h, w, _ = kernels_om.shape
    c = k // 2
    pad = jnp.pad(kernels_om, ((0, 0), (0, 0), (c, c), (c, c), (0, 0)))
    lo = 2 * c - (k - 1)  # the first offset whose mirror 2c - t lies in the tile (1 for even K)
    # kernels[2c - t][x + t - c] for every kept offset t
    mirrored = jnp.stack(
        [
            jnp.stack([pad[2 * c - ty, 2 * c - tx, ty : ty + h, tx : tx + w] for tx in range(lo, k)])
            for ty in range(lo, k)
        ]
    )
    return jnp.pad(0.5 * (kernels_om[lo:, lo:] + mirrored), ((lo, 0), (lo, 0), (0, 0), (0, 0), (0, 0)))


def to_tiles(footprints_om: jax.Array) -> jax.Array:
    """Offset-major ``(K, K, H, W, C)`` -> the public layout ``(H, W, K, K, C)``."""
    return jnp.transpose(footprints_om, (2, 3, 0, 1, 4))
