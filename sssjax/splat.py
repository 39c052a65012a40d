"""Light transport by footprint splatting, its adjoint, and projector sampling.

docs/design.md "Light transport and footprints"; paper, section "Inference and Relighting": each
camera pixel ``x`` owns a footprint ``F_x``, a ``(K, K, C)`` tile whose centre ``(K//2, K//2)``
sits on ``x``; a projector image ``P`` renders the camera image

    C[y] = sum_x F_x[y - x + K//2] * w_x,      w_x = P(pi(x))  (bilinear)

Light that lands outside the image is lost and no light enters from outside it. ``K`` may be
odd or even; the centre is always ``K//2``, so the tile spans offsets ``-K//2 .. K-1-K//2``.

Layouts. The public :func:`splat` / :func:`gather` take footprints ``(H, W, K, K, C)`` (one tile
per pixel, as the network predicts them). The fast path is the *offset-major* layout
``(K, K, H, W, C)`` (:func:`splat_offset_major` / :func:`gather_offset_major`): for a fixed
offset ``d`` the slab ``F[dy, dx]`` is one contiguous image, so the sum over offsets streams the
footprints once, in order (docs/measurements.md: the per-pixel layout topped out near 13% of memory
bandwidth). Code that can produce footprints in that layout (the simulator, relighting) should.
The public functions read the per-pixel layout in place, about half as fast; transposing first
(:func:`to_offset_major`) costs several splats, so they do not.

Formulation. No scatter-add: for each offset ``(dy, dx)`` the product ``F[dy, dx] * w`` is added
into a shifted window of a padded output (a gather over the ``K*K`` offsets). Rows are processed
in blocks sized so the block's accumulator and weights stay in the core's L2 cache, which leaves
the footprint stream as the only traffic to memory. Patterns ``(P, H, W, C)`` are the inner
loop: each footprint element is read once and used for every pattern. Channels are folded into
the row (``(W, C) -> W*C``), so a shift by ``dx`` pixels is a shift by ``dx*C`` elements. In the
per-pixel layout, one fused loop per (row block, ``dy``) sums the ``K`` shifted ``dx`` taps, so
each pixel's contiguous ``(K, C)`` tile row is read from memory once.

Multi-device. XLA:CPU runs one fused loop on one thread per device, so to use more cores pass
``mesh=``: rows are split over the mesh's devices with ``jax.shard_map``; each device splats its
rows into a local output with a ``K-1`` row halo and the halos are exchanged with the
neighbouring devices (``ppermute``). Results equal the single-device ones up to float rounding
(the halo rows are summed in another order).

Memory. Outputs are ``P x H x W x C``, small next to the footprints, and the accumulators are
in-place loop carries, so no call writes a large fresh buffer (docs/measurements.md: page faults made a
fresh 1 GiB output 5x slower than a donated one). Only :func:`to_offset_major` and the footprint
cotangent are footprint-sized, by nature.

Gradients. splat and gather are linear in both arguments and carry custom VJPs: the weight
cotangent of a splat is a gather (and vice versa), and the footprint cotangent is the outer
product ``ct[x + d - K//2] * w[x]``, built offset by offset (in the footprints' own layout),
never by scatter. Reverse mode only (``jax.grad`` / ``jax.vjp``), not ``jax.jvp``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# Bytes of accumulator + weights a row block may occupy: half the 2 MiB per-core L2 of the
# machines measured in docs/measurements.md, leaving room for the footprint stream.
_BLOCK_BYTES = 1 << 20
_MIN_BLOCK_ROWS = 8
# Per-pixel layout: footprint bytes of one (row block, dy) pass, re-read K times from cache.
_HW_BLOCK_BYTES = 1 << 18


# ----------------------------------------------------------------------------- validation


def _check_footprints(footprints: jax.Array, name: str, offset_major: bool) -> tuple[int, int, int, int]:
    """Return ``(K, H, W, C)`` of a footprint array, or raise naming ``name``."""
    layout = "(K, K, H, W, C)" if offset_major else "(H, W, K, K, C)"
    if footprints.ndim != 5:
        raise ValueError(f"{name}: expected a rank-5 array {layout}, got shape {tuple(footprints.shape)}")
    if offset_major:
        k0, k1, h, w, c = footprints.shape
    else:
        h, w, k0, k1, c = footprints.shape
    if k0 != k1:
        raise ValueError(
            f"{name}: footprint tiles must be square {layout}, got K sizes {k0} x {k1} "
            f"(shape {tuple(footprints.shape)})"
        )
    if k0 < 1 or h < 1 or w < 1 or c < 1:
        raise ValueError(f"{name}: every dimension must be >= 1, got shape {tuple(footprints.shape)}")
    if not jnp.issubdtype(footprints.dtype, jnp.floating):
        raise ValueError(f"{name}: expected a floating dtype, got {footprints.dtype}")
    return k0, h, w, c


def _check_image(image: jax.Array, name: str, h: int, w: int, c: int) -> bool:
    """Validate ``(H, W, C)`` or ``(P, H, W, C)`` against the footprints; return ``batched``."""
    if image.ndim not in (3, 4):
        raise ValueError(f"{name}: expected (H, W, C) or (P, H, W, C), got shape {tuple(image.shape)}")
    if tuple(image.shape[-3:]) != (h, w, c):
        raise ValueError(
            f"{name}: spatial size and channels {tuple(image.shape[-3:])} do not match the "
            f"footprints' (H, W, C) = {(h, w, c)}"
        )
    if image.ndim == 4 and image.shape[0] < 1:
        raise ValueError(f"{name}: the pattern batch is empty, shape {tuple(image.shape)}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise ValueError(f"{name}: expected a floating dtype, got {image.dtype}")
    return image.ndim == 4


def _mesh_split(mesh: Mesh, h: int, k: int) -> int:
    """Number of row shards for ``mesh``; raise if the rows cannot be split evenly with halos."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh or None, got {type(mesh).__name__}")
    n = int(mesh.size)
    if h % n:
        raise ValueError(f"mesh: the footprints' H = {h} rows must divide evenly over the mesh's {n} devices")
    if n > 1 and h // n < k - 1:
        raise ValueError(
            f"mesh: each of the {n} devices gets {h // n} rows, fewer than the K - 1 = {k - 1} "
            "row halo; use fewer devices"
        )
    return n


# ----------------------------------------------------------------------------- local kernels
# Images are row-folded, (P, h, W*C), padded ones (P, h + K - 1, (W + K - 1) * C), ``h`` the local
# (per device) rows. Footprints come in one of two layouts:
#   "om": offset-major folded (K, K, h, W*C): each tap is a contiguous image; per tap one in-place
#         shifted update of an L2-resident row block (no bounds checks, contiguous rows).
#   "hw": per-pixel (h, W, K, K, C): for a fixed dy a pixel's K*C values are contiguous, so the
#         sum over dx is one fused loop per (row block, dy) that reads each pixel's row once.


def _row_blocks(h: int, rows: int):
    """Number of blocks and the start row of block ``b``; the last block is moved back so it
    stays inside the image (its first rows then repeat rows of the previous block)."""
    nb = -(-h // rows)
    return nb, (lambda b: jnp.minimum(b * rows, h - rows))


def _fresh_rows(wb: jax.Array, r0: jax.Array, b: jax.Array, rows: int, axis: int) -> jax.Array:
    """Zero the weights of rows a shifted last block shares with the previous block."""
    shape = [1] * wb.ndim
    shape[axis] = rows
    fresh = ((r0 + jnp.arange(rows)) >= b * rows).reshape(shape)
    return jnp.where(fresh, wb, 0)


def _om_rows(h: int, w: int, k: int, c: int, p: int) -> int:
    row_bytes = p * (w + k - 1) * c * 4
    return int(min(h, max(_BLOCK_BYTES // row_bytes - (k - 1), _MIN_BLOCK_ROWS)))


def _hw_rows(h: int, w: int, k: int, c: int) -> int:
    return int(min(h, max(_HW_BLOCK_BYTES // (w * k * c * 4), 1)))


def _splat_local(f: jax.Array, wm: jax.Array, k: int, c: int, dtype, layout: str) -> jax.Array:
    """Padded splat ``out[p, x + d] += F[d, x] * w[p, x]``: ``(P, h + K - 1, (W + K - 1) * C)``."""
    p, h, wc = wm.shape
    w = wc // c
    lc = (w + k - 1) * c
    rows = _om_rows(h, w, k, c, p) if layout == "om" else _hw_rows(h, w, k, c)
    nb, start = _row_blocks(h, rows)
    ragged = h % rows != 0

    def om_row(r0, wb):
        def tap_row(dy, acc):
            f_row = lax.dynamic_slice(f, (dy, 0, r0, 0), (1, k, rows, wc))[0]
            for dx in range(k):  # static dx: constant shifts, one in-place fused update each
                cur = lax.dynamic_slice(acc, (0, dy, dx * c), (p, rows, wc))
                acc = lax.dynamic_update_slice(acc, cur + f_row[dx].astype(dtype)[None] * wb, (0, dy, dx * c))
            return acc

        return tap_row

    def hw_row(r0, wb):
        wb4 = wb.reshape(p, rows, w, c)

        def tap_row(dy, acc):
            f_row = lax.dynamic_slice(f, (r0, 0, dy, 0, 0), (rows, w, 1, k, c))[:, :, 0].astype(dtype)
            s = 0
            for dx in range(k):  # fused into one loop: each pixel's (K, C) row is read once
                s = s + jnp.pad(f_row[None, :, :, dx] * wb4, ((0, 0), (0, 0), (dx, k - 1 - dx), (0, 0)))
            cur = lax.dynamic_slice(acc, (0, dy, 0), (p, rows, lc))
            return lax.dynamic_update_slice(acc, cur + s.reshape(p, rows, lc), (0, dy, 0))

        return tap_row

    def block(b, out):
        r0 = start(b)
        wb = lax.dynamic_slice_in_dim(wm, r0, rows, 1).astype(dtype)
        if ragged:
            wb = _fresh_rows(wb, r0, b, rows, axis=1)
        tap_row = (om_row if layout == "om" else hw_row)(r0, wb)
        acc = lax.fori_loop(0, k, tap_row, jnp.zeros((p, rows + k - 1, lc), dtype))
        cur = lax.dynamic_slice_in_dim(out, r0, rows + k - 1, 1)
        return lax.dynamic_update_slice_in_dim(out, cur + acc, r0, 1)

    return lax.fori_loop(0, nb, block, jnp.zeros((p, h + k - 1, lc), dtype))


def _gather_local(f: jax.Array, img_pad: jax.Array, k: int, c: int, dtype, layout: str) -> jax.Array:
    """``g[p, x] = sum_d F[d, x] * img_pad[p, x + d]``: ``(P, h, W * C)``."""
    p = img_pad.shape[0]
    h = img_pad.shape[1] - (k - 1)
    lc = img_pad.shape[2]
    w = lc // c - (k - 1)
    wc = w * c
    rows = _om_rows(h, w, k, c, p) if layout == "om" else _hw_rows(h, w, k, c)
    nb, start = _row_blocks(h, rows)

    def om_row(r0, img_b):
        def tap_row(dy, acc):
            f_row = lax.dynamic_slice(f, (dy, 0, r0, 0), (1, k, rows, wc))[0]
            img_row = lax.dynamic_slice_in_dim(img_b, dy, rows, 1)
            for dx in range(k):
                acc = acc + f_row[dx].astype(dtype)[None] * img_row[:, :, dx * c : dx * c + wc]
            return acc

        return tap_row

    def hw_row(r0, img_b):
        img4 = img_b.reshape(p, rows + k - 1, w + k - 1, c)

        def tap_row(dy, acc):
            f_row = lax.dynamic_slice(f, (r0, 0, dy, 0, 0), (rows, w, 1, k, c))[:, :, 0].astype(dtype)
            img_row = lax.dynamic_slice_in_dim(img4, dy, rows, 1)
            s = 0
            for dx in range(k):  # a reduction over each pixel's contiguous (K, C) row
                s = s + f_row[None, :, :, dx] * img_row[:, :, dx : dx + w]
            return acc + s.reshape(p, rows, wc)

        return tap_row

    def block(b, g):
        r0 = start(b)
        img_b = lax.dynamic_slice_in_dim(img_pad, r0, rows + k - 1, 1).astype(dtype)
        tap_row = (om_row if layout == "om" else hw_row)(r0, img_b)
        acc = lax.fori_loop(0, k, tap_row, jnp.zeros((p, rows, wc), dtype))
        # Rows a shifted last block shares with the previous one are recomputed identically.
        return lax.dynamic_update_slice_in_dim(g, acc, r0, 1)

    return lax.fori_loop(0, nb, block, jnp.zeros((p, h, wc), dtype))


def _outer_local(a: jax.Array, b_pad: jax.Array, k: int, c: int, dtype, layout: str) -> jax.Array:
    """Footprint cotangent ``G[d, x] = sum_p a[p, x] * b_pad[p, x + d]`` in ``layout``:
    ``(K, K, h, W * C)`` ("om") or ``(h, W, K, K, C)`` ("hw")."""
    p, h, wc = a.shape
    w = wc // c
    a32 = a.astype(jnp.float32)
    if layout == "om":

        def tap(i, out):
            dy, dx = i // k, i % k
            win = lax.dynamic_slice(b_pad, (0, dy, dx * c), (p, h, wc)).astype(jnp.float32)
            return lax.dynamic_update_slice(out, jnp.sum(a32 * win, axis=0).astype(dtype)[None], (i, 0, 0))

        return lax.fori_loop(0, k * k, tap, jnp.zeros((k * k, h, wc), dtype)).reshape(k, k, h, wc)

    a4 = a32.reshape(p, h, w, c)
    b4 = b_pad.reshape(p, h + k - 1, w + k - 1, c)

    def tap_row(dy, out):
        rows_b = lax.dynamic_slice_in_dim(b4, dy, h, 1).astype(jnp.float32)
        slab = jnp.stack([jnp.sum(a4 * rows_b[:, :, dx : dx + w], axis=0) for dx in range(k)], axis=2)
        return lax.dynamic_update_slice(out, slab.astype(dtype)[:, :, None], (0, 0, dy, 0, 0))

    return lax.fori_loop(0, k, tap_row, jnp.zeros((h, w, k, k, c), dtype))


def _pad_image(img: jax.Array, k: int, c: int) -> jax.Array:
    """``(P, h, W*C) -> (P, h + K - 1, (W + K - 1) * C)`` with ``K//2`` zeros before, ``K-1-K//2`` after."""
    lo, hi = k // 2, k - 1 - k // 2
    return jnp.pad(img, ((0, 0), (lo, hi), (lo * c, hi * c)))


# ----------------------------------------------------------------------------- device dispatch


def _row_spec(mesh: Mesh, axis: int, ndim: int) -> PartitionSpec:
    spec = [None] * ndim
    spec[axis] = tuple(mesh.axis_names)
    return PartitionSpec(*spec)


def _f_spec(mesh: Mesh, layout: str) -> PartitionSpec:
    return _row_spec(mesh, 2, 4) if layout == "om" else _row_spec(mesh, 0, 5)


def _splat_impl(f, wm, k: int, c: int, mesh: Mesh | None, dtype, layout: str) -> jax.Array:
    """Footprints (layout), weights ``(P, H, W*C)`` -> ``(P, H, W*C)`` (cropped to the image)."""
    lo = k // 2
    _, h, wc = wm.shape
    if mesh is None or mesh.size == 1:
        out = _splat_local(f, wm, k, c, dtype, layout)
        return out[:, lo : lo + h, lo * c : lo * c + wc]
    axes = tuple(mesh.axis_names)
    n = int(mesh.size)

    def body(f_l, wm_l):
        hl = wm_l.shape[1]
        out = _splat_local(f_l, wm_l, k, c, dtype, layout)[:, :, lo * c : lo * c + wc]
        own = out[:, lo : lo + hl]
        # Rows above this shard belong to the previous device, rows below to the next one.
        up = lax.ppermute(out[:, :lo], axes, [(i + 1, i) for i in range(n - 1)])
        down = lax.ppermute(out[:, lo + hl :], axes, [(i, i + 1) for i in range(n - 1)])
        if lo:
            own = own.at[:, hl - lo :].add(up)
        if k - 1 - lo:
            own = own.at[:, : k - 1 - lo].add(down)
        return own

    return jax.shard_map(
        body,
        mesh=mesh,
        in_specs=(_f_spec(mesh, layout), _row_spec(mesh, 1, 3)),
        out_specs=_row_spec(mesh, 1, 3),
        check_vma=False,
    )(f, wm)


def _halo_rows(x_pad: jax.Array, axes: tuple, hl: int, k: int) -> jax.Array:
    """This device's rows ``[i*hl, i*hl + hl + K - 1)`` of a replicated padded image."""
    i = lax.axis_index(axes)
    return lax.dynamic_slice_in_dim(x_pad, i * hl, hl + k - 1, 1)


def _gather_impl(f, im, k: int, c: int, mesh: Mesh | None, dtype, layout: str) -> jax.Array:
    """Footprints (layout), image ``(P, H, W*C)`` -> ``(P, H, W*C)``."""
    im_pad = _pad_image(im, k, c)
    if mesh is None or mesh.size == 1:
        return _gather_local(f, im_pad, k, c, dtype, layout)
    axes = tuple(mesh.axis_names)
    hl = im.shape[1] // mesh.size

    def body(f_l, im_pad_r):
        return _gather_local(f_l, _halo_rows(im_pad_r, axes, hl, k), k, c, dtype, layout)

    # The image is small next to the footprints: replicate it and let each device cut its halo.
    return jax.shard_map(
        body,
        mesh=mesh,
        in_specs=(_f_spec(mesh, layout), PartitionSpec()),
        out_specs=_row_spec(mesh, 1, 3),
        check_vma=False,
    )(f, im_pad)


def _outer_impl(a, b, k: int, c: int, mesh: Mesh | None, dtype, layout: str) -> jax.Array:
    """``(P, H, W*C), (P, H, W*C)`` -> footprints (layout): ``G[d, x] = sum_p a[p, x] b[p, x + d - K//2]``."""
    b_pad = _pad_image(b, k, c)
    if mesh is None or mesh.size == 1:
        return _outer_local(a, b_pad, k, c, dtype, layout)
    axes = tuple(mesh.axis_names)
    hl = a.shape[1] // mesh.size

    def body(a_l, b_pad_r):
        return _outer_local(a_l, _halo_rows(b_pad_r, axes, hl, k), k, c, dtype, layout)

    return jax.shard_map(
        body,
        mesh=mesh,
        in_specs=(_row_spec(mesh, 1, 3), PartitionSpec()),
        out_specs=_f_spec(mesh, layout),
        check_vma=False,
    )(a, b_pad)


# ----------------------------------------------------------------------------- linear ops + VJPs
# f is "om" (K, K, H, W*C) or "hw" (H, W, K, K, C); x is (P, H, W*C); c, mesh, layout are static.


def _k_of(f: jax.Array, layout: str) -> int:
    return f.shape[0] if layout == "om" else f.shape[2]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _splat_folded(f: jax.Array, wm: jax.Array, c: int, mesh: Mesh | None, layout: str) -> jax.Array:
    dtype = jnp.result_type(f.dtype, wm.dtype)
    return _splat_impl(f, wm, _k_of(f, layout), c, mesh, dtype, layout)


def _splat_fwd(f, wm, c, mesh, layout):
    return _splat_folded(f, wm, c, mesh, layout), (f, wm)


def _splat_bwd(c, mesh, layout, res, ct):
    f, wm = res
    d_w = _gather_folded(f, ct, c, mesh, layout).astype(wm.dtype)
    d_f = _outer_impl(wm, ct, _k_of(f, layout), c, mesh, f.dtype, layout)
    return d_f, d_w


_splat_folded.defvjp(_splat_fwd, _splat_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _gather_folded(f: jax.Array, im: jax.Array, c: int, mesh: Mesh | None, layout: str) -> jax.Array:
    dtype = jnp.result_type(f.dtype, im.dtype)
    return _gather_impl(f, im, _k_of(f, layout), c, mesh, dtype, layout)


def _gather_fwd(f, im, c, mesh, layout):
    return _gather_folded(f, im, c, mesh, layout), (f, im)


def _gather_bwd(c, mesh, layout, res, ct):
    f, im = res
    d_im = _splat_folded(f, ct, c, mesh, layout).astype(im.dtype)
    d_f = _outer_impl(ct, im, _k_of(f, layout), c, mesh, f.dtype, layout)
    return d_f, d_im


_gather_folded.defvjp(_gather_fwd, _gather_bwd)


def _place(x, sharding: NamedSharding):
    """Move a concrete array onto ``sharding`` (eager calls with arrays committed elsewhere would
    fail); under a trace, leave placement to jit."""
    if isinstance(x, jax.core.Tracer):
        return x
    if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):
        return x
    return jax.device_put(x, sharding)


def _apply(op, f: jax.Array, x: jax.Array, mesh: Mesh | None, layout: str) -> jax.Array:
    if mesh is not None and mesh.size > 1:
        f = _place(f, NamedSharding(mesh, _row_spec(mesh, 2 if layout == "om" else 0, 5)))
        x = _place(x, NamedSharding(mesh, PartitionSpec()))
    return _apply_jit(op, f, x, mesh, layout)


# Jitted, so an eager call compiles once per shape: the kernels' loops and custom VJPs, run eagerly,
# would be traced and compiled again at every call (about 1 s per 64 x 64 render).
@functools.partial(jax.jit, static_argnums=(0, 3, 4))
def _apply_jit(op, f: jax.Array, x: jax.Array, mesh: Mesh | None, layout: str) -> jax.Array:
    batched = x.ndim == 4
    xb = x if batched else x[None]
    p, h, w, c = xb.shape
    if layout == "om":
        k = f.shape[0]
        f = jnp.reshape(f, (k, k, h, w * c))
    out = op(f, jnp.reshape(xb, (p, h, w * c)), c, mesh, layout).reshape(p, h, w, c)
    return out if batched else out[0]


# ----------------------------------------------------------------------------- public API


def to_offset_major(footprints: jax.Array) -> jax.Array:
    """Reorder footprints ``(H, W, K, K, C)`` to the offset-major layout ``(K, K, H, W, C)``.

    ``out[dy, dx, y, x] = footprints[y, x, dy, dx]``. A full transpose, which on XLA:CPU costs
    more than one :func:`splat` of the per-pixel layout: worth it only for footprints splatted
    many times; better, produce the offset-major layout directly.
    """
    k, h, w, c = _check_footprints(footprints, "footprints", offset_major=False)

    def row(y, out):
        # One image row at a time: its (W, K, K, C) source stays in cache while the K*K
        # destination runs are written (a whole-array transpose misses cache on every element).
        src = lax.dynamic_slice_in_dim(footprints, y, 1, 0)
        return lax.dynamic_update_slice(out, jnp.transpose(src, (2, 3, 0, 1, 4)), (0, 0, y, 0, 0))

    return lax.fori_loop(0, h, row, jnp.zeros((k, k, h, w, c), footprints.dtype))


def offset_major_sharding(mesh: Mesh) -> NamedSharding:
    """The sharding the ``mesh=`` path expects for ``(K, K, H, W, C)`` footprints: rows (axis 2)
    split over all of the mesh's devices. Place footprints once with
    ``jax.device_put(fo, offset_major_sharding(mesh))``; otherwise every call reshards (copies) them."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh, got {type(mesh).__name__}")
    return NamedSharding(mesh, _row_spec(mesh, 2, 5))


def pixel_major_sharding(mesh: Mesh) -> NamedSharding:
    """As :func:`offset_major_sharding` for per-pixel ``(H, W, K, K, C)`` footprints (rows = axis 0)."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh, got {type(mesh).__name__}")
    return NamedSharding(mesh, _row_spec(mesh, 0, 5))


def splat_offset_major(footprints_om: jax.Array, weights: jax.Array, *, mesh: Mesh | None = None) -> jax.Array:
    """Splat offset-major footprints weighted by per-pixel projector colours (docs/design.md light
    transport; paper "Inference and Relighting"): ``C[y] = sum_x F_x[y - x + K//2] * w_x``.

    The fast path: footprints are streamed once, in memory order, for all patterns.

    Args:
      footprints_om: ``(K, K, H, W, C)``; ``footprints_om[dy, dx, y, x]`` is the light pixel
        ``(y, x)`` sends to pixel ``(y + dy - K//2, x + dx - K//2)``. Any float dtype (float16
        is read as such and multiplied in the result dtype).
      weights: ``(H, W, C)`` or a batch of patterns ``(P, H, W, C)``: ``w_x = P(pi(x))``.
      mesh: optional; split the rows over all of its devices (``jax.shard_map``, a ``K-1``
        row halo exchanged between neighbours): the way to use more than one core on XLA:CPU.
        ``H`` must divide evenly over the devices and each needs at least ``K-1`` rows. Place
        the footprints with :func:`offset_major_sharding` first, or every call reshards them.

    Returns:
      ``(H, W, C)`` or ``(P, H, W, C)``; light that would land outside the image is dropped.
      Differentiable in both arguments (reverse mode).
    """
    k, h, w, c = _check_footprints(footprints_om, "footprints_om", offset_major=True)
    _check_image(weights, "weights", h, w, c)
    if mesh is not None:
        _mesh_split(mesh, h, k)
    return _apply(_splat_folded, footprints_om, weights, mesh, "om")


def gather_offset_major(footprints_om: jax.Array, image: jax.Array, *, mesh: Mesh | None = None) -> jax.Array:
    """Adjoint of :func:`splat_offset_major` in the weights: ``g[x] = sum_d F_x[d] * image[x + d - K//2]``
    (zero outside the image), so ``<splat(F, w), c> == <w, gather(F, c)>``. This is what the
    relit-image loss back-propagates through (docs/design.md).

    Args:
      footprints_om: ``(K, K, H, W, C)`` (see :func:`splat_offset_major`).
      image: ``(H, W, C)`` or ``(P, H, W, C)`` camera-space image(s).
      mesh: optional; split the rows over all of its devices (``jax.shard_map``, a ``K-1``
        row halo exchanged between neighbours): the way to use more than one core on XLA:CPU.
        ``H`` must divide evenly over the devices and each needs at least ``K-1`` rows. Place
        the footprints with :func:`offset_major_sharding` first, or every call reshards them.
        The image is replicated; each device cuts its rows plus halo.

    Returns:
      ``(H, W, C)`` or ``(P, H, W, C)``. Differentiable in both arguments (reverse mode).
    """
    k, h, w, c = _check_footprints(footprints_om, "footprints_om", offset_major=True)
    _check_image(image, "image", h, w, c)
    if mesh is not None:
        _mesh_split(mesh, h, k)
    return _apply(_gather_folded, footprints_om, image, mesh, "om")


def splat(footprints: jax.Array, weights: jax.Array, *, mesh: Mesh | None = None) -> jax.Array:
    """Render ``C[y] = sum_x F_x[y - x + K//2] * w_x`` from per-pixel footprints (docs/design.md light
    transport; paper "Inference and Relighting": each footprint, weighted by the bilinearly
    sampled projector colour, is splatted into the framebuffer).

    Args:
      footprints: ``(H, W, K, K, C)``; ``footprints[y, x]`` is pixel ``(y, x)``'s tile, centre
        ``(K//2, K//2)`` on the pixel. ``K`` odd or even.
      weights: ``(H, W, C)`` projector colour at each pixel's correspondence, or ``(P, H, W, C)``
        for ``P`` patterns (the footprints are read once for all of them).
      mesh: optional; split the rows over all of its devices (``jax.shard_map``, a ``K-1``
        row halo exchanged between neighbours): the way to use more than one core on XLA:CPU.
        ``H`` must divide evenly over the devices and each needs at least ``K-1`` rows. Place
        the footprints with :func:`pixel_major_sharding` first, or every call reshards them.

    Returns:
      ``(H, W, C)`` or ``(P, H, W, C)``. Differentiable in both arguments (reverse mode).

    Reads the per-pixel layout in place (one fused pass per tile row ``dy``): roughly half the
    speed of :func:`splat_offset_major`, and far cheaper than :func:`to_offset_major` first
    (``experiments/benchmarks/bench_splat.py``).
    """
    k, h, w, c = _check_footprints(footprints, "footprints", offset_major=False)
    _check_image(weights, "weights", h, w, c)
    if mesh is not None:
        _mesh_split(mesh, h, k)
    return _apply(_splat_folded, footprints, weights, mesh, "hw")


@jax.jit
def splat_rows(footprints: jax.Array, weights: jax.Array) -> jax.Array:
    """:func:`splat` keeping the light that leaves the image's rows: ``(P, H + K - 1, W, C)``, row
    ``i`` being image row ``i - K//2`` (columns cropped to the image as in :func:`splat`). A band of
    rows splatted this way is added into its place in a larger framebuffer
    (:func:`sssjax.inference.relight_streamed`): rows ``K//2 .. K//2 + H`` equal :func:`splat`.

    Args: ``footprints (H, W, K, K, C)``, ``weights (P, H, W, C)``. Forward only (inference).
    """
    k, h, w, c = _check_footprints(footprints, "footprints", offset_major=False)
    _check_image(weights, "weights", h, w, c)
    p = weights.shape[0]
    dtype = jnp.result_type(footprints.dtype, weights.dtype)
    out = _splat_local(footprints, jnp.reshape(weights, (p, h, w * c)), k, c, dtype, "hw")
    lo = k // 2
    return out[:, :, lo * c : lo * c + w * c].reshape(p, h + k - 1, w, c)


def gather(footprints: jax.Array, image: jax.Array, *, mesh: Mesh | None = None) -> jax.Array:
    """Adjoint of :func:`splat` in the weights: ``g[x] = sum_d F_x[d] * image[x + d - K//2]``
    (zero outside the image); ``<splat(F, w), c> == <w, gather(F, c)>``.

    Args:
      footprints: ``(H, W, K, K, C)``.
      image: ``(H, W, C)`` or ``(P, H, W, C)``.
      mesh: optional; split the rows over all of its devices (``jax.shard_map``, a ``K-1``
        row halo exchanged between neighbours): the way to use more than one core on XLA:CPU.
        ``H`` must divide evenly over the devices and each needs at least ``K-1`` rows. Place
        the footprints with :func:`pixel_major_sharding` first, or every call reshards them.

    Returns:
      ``(H, W, C)`` or ``(P, H, W, C)``. Differentiable in both arguments (reverse mode).
    """
    k, h, w, c = _check_footprints(footprints, "footprints", offset_major=False)
    _check_image(image, "image", h, w, c)
    if mesh is not None:
        _mesh_split(mesh, h, k)
    return _apply(_gather_folded, footprints, image, mesh, "hw")


@functools.partial(jax.jit, static_argnames=("fill",))
def sample_projector(pattern: jax.Array, correspondence: jax.Array, *, fill: float = 0.0) -> jax.Array:
    """Projector colour at each camera pixel's correspondence, ``w_x = P(pi(x))``, bilinearly
    interpolated (paper "Inference and Relighting": "the bilinearly interpolated projector
    pixel's color").

    Projector pixel ``(j_y, j_x)`` has its centre at integer coordinates and covers
    ``[j - 0.5, j + 0.5)``. A coordinate inside the projector's area,
    ``-0.5 <= x_p < Wp - 0.5`` and ``-0.5 <= y_p < Hp - 0.5``, is interpolated with the edge
    pixels repeated (the half-pixel rim clamps to the edge value, as ``cv2.remap`` with
    ``BORDER_REPLICATE``); coordinates outside it, or NaN, get ``fill``.

    Args:
      pattern: ``(Hp, Wp, C)`` or a batch ``(P, Hp, Wp, C)`` of linear projector images.
      correspondence: ``(H, W, 2)``, ``[..., 0] = x_p``, ``[..., 1] = y_p`` in projector pixels.
      fill: value for pixels whose correspondence is invalid or outside the projector.

    Returns:
      ``(H, W, C)`` or ``(P, H, W, C)``. Differentiable in ``pattern``.
    """
    if pattern.ndim not in (3, 4):
        raise ValueError(f"pattern: expected (Hp, Wp, C) or (P, Hp, Wp, C), got shape {tuple(pattern.shape)}")
    if correspondence.ndim != 3 or correspondence.shape[-1] != 2:
        raise ValueError(
            f"correspondence: expected (H, W, 2) with [..., 0] = x_p, [..., 1] = y_p, "
            f"got shape {tuple(correspondence.shape)}"
        )
    hp, wp = pattern.shape[-3], pattern.shape[-2]
    if hp < 1 or wp < 1:
        raise ValueError(f"pattern: projector size must be >= 1 x 1, got shape {tuple(pattern.shape)}")
    dtype = jnp.result_type(pattern.dtype, jnp.float32)
    xp = correspondence[..., 0].astype(jnp.float32)
    yp = correspondence[..., 1].astype(jnp.float32)
    inside = (xp >= -0.5) & (xp < wp - 0.5) & (yp >= -0.5) & (yp < hp - 0.5)  # False for NaN
    xc = jnp.clip(jnp.where(inside, xp, 0.0), 0.0, wp - 1.0)
    yc = jnp.clip(jnp.where(inside, yp, 0.0), 0.0, hp - 1.0)
    x0f, y0f = jnp.floor(xc), jnp.floor(yc)
    fx, fy = (xc - x0f)[..., None], (yc - y0f)[..., None]
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    x1, y1 = jnp.minimum(x0 + 1, wp - 1), jnp.minimum(y0 + 1, hp - 1)
    pat = jnp.asarray(pattern, dtype)

    def at(yi, xi):
        return pat[..., yi, xi, :]  # (H, W, C) or (P, H, W, C)

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    value = top * (1 - fy) + bottom * fy
    return jnp.where(inside[..., None], value, jnp.asarray(fill, dtype))


def projector_light(
    pattern: jax.Array, correspondence: jax.Array, extent: jax.Array | None = None, *, fill: float = 0.0
) -> jax.Array:
    """``w_x``: :func:`sample_projector` (bilinear, the paper's) where ``extent`` is None, else
    :func:`sample_projector_box` (a projector of box pixels seen by camera pixels ``extent``
    projector px wide; docs/fidelity.md, "Physically based captures")."""
    if extent is None:
        return sample_projector(pattern, correspondence, fill=fill)
    return sample_projector_box(pattern, correspondence, extent, fill=fill)


def pixel_extent(correspondence: np.ndarray, mask: np.ndarray, window: int = 5) -> np.ndarray:
    """Each camera pixel's side in projector px, ``sqrt|det d pi / d x|`` ``(H, W)``, from a
    correspondence ``(H, W, 2)``: central differences, then the median over ``window`` x ``window``
    px (robust to the decode's noise and to the jumps at depth edges, where a mean would mix the
    two sides); the median of ``mask`` where the differences are undefined."""
    import cv2

    corr = np.asarray(correspondence, np.float32)
    gy, gx = np.gradient(corr, axis=0), np.gradient(corr, axis=1)
    raw = np.sqrt(np.abs(gx[..., 0] * gy[..., 1] - gx[..., 1] * gy[..., 0]))
    ok = np.asarray(mask, bool) & np.isfinite(raw) & (raw > 0)
    med = float(np.median(raw[ok])) if ok.any() else 1.0
    filled = np.where(ok, raw, med).astype(np.float32)
    return cv2.medianBlur(filled, window if window in (3, 5) else 5).astype(np.float32)


def box_taps(x: jax.Array, a: jax.Array, n: int) -> tuple[list[jax.Array], list[jax.Array]]:
    """Indices and weights of the projector pixels (boxes ``[j - 1/2, j + 1/2)``) that the interval
    ``[x - a/2, x + a/2]`` covers, per unit length, for ``0 < a <= 1``: the centre pixel and its
    neighbours (at most one of the two has weight), clamped to ``[0, n)``."""
    j = jnp.floor(x + 0.5)
    c = x - j  # in [-1/2, 1/2)
    right = jnp.maximum(0.0, c + 0.5 * a - 0.5) / a
    left = jnp.maximum(0.0, 0.5 * a - 0.5 - c) / a
    ji = j.astype(jnp.int32)
    idx = [jnp.clip(ji + d, 0, n - 1) for d in (-1, 0, 1)]
    return idx, [left, 1.0 - left - right, right]


def sample_projector_box(
    pattern: jax.Array, correspondence: jax.Array, extent: jax.Array | float, *, fill: float = 0.0
) -> jax.Array:
    """Projector light over each camera pixel's patch, for a projector of box pixels (a DLP's):
    ``w_x`` is the mean of the piecewise-constant pattern over the square of side ``extent``
    (projector px) centred at ``pi(x)``, taken per axis. ``extent = 1`` is exactly
    :func:`sample_projector` (bilinear interpolation is the box pixel averaged over one projector
    pixel); where the camera is finer than the projector (``extent < 1``, e.g.
    ``sqrt|det d pi / d x|``, 0.5 on the paper's rig) edges are sharper than bilinear makes them.
    Extents above 1 are clamped to 1.

    Args:
      pattern: ``(Hp, Wp, C)`` or ``(P, Hp, Wp, C)``.
      correspondence: ``(H, W, 2)`` ``(x_p, y_p)``; NaN or outside the projector gets ``fill``.
      extent: a scalar or ``(H, W)``: the camera pixel's side in projector px.

    Returns:
      ``(H, W, C)`` or ``(P, H, W, C)``. Differentiable in ``pattern``.
    """
    if pattern.ndim not in (3, 4):
        raise ValueError(f"pattern: expected (Hp, Wp, C) or (P, Hp, Wp, C), got shape {tuple(pattern.shape)}")
    if correspondence.ndim != 3 or correspondence.shape[-1] != 2:
        raise ValueError(f"correspondence: expected (H, W, 2), got shape {tuple(correspondence.shape)}")
    hp, wp = pattern.shape[-3], pattern.shape[-2]
    dtype = jnp.result_type(pattern.dtype, jnp.float32)
    xp = correspondence[..., 0].astype(jnp.float32)
    yp = correspondence[..., 1].astype(jnp.float32)
    inside = (xp >= -0.5) & (xp < wp - 0.5) & (yp >= -0.5) & (yp < hp - 0.5)  # False for NaN
    a = jnp.clip(jnp.broadcast_to(jnp.asarray(extent, jnp.float32), xp.shape), 1e-3, 1.0)
    a = jnp.where(jnp.isfinite(a), a, 1.0)
    xi, wx = box_taps(jnp.where(inside, xp, 0.0), a, wp)
    yi, wy = box_taps(jnp.where(inside, yp, 0.0), a, hp)
    pat = jnp.asarray(pattern, dtype)
    value = sum(
        pat[..., yi[r], xi[q], :] * (wy[r] * wx[q])[..., None].astype(dtype) for r in range(3) for q in range(3)
    )
    return jnp.where(inside[..., None], value, jnp.asarray(fill, dtype))
