"""Relighting from predicted footprints, streamed in bands of rows (paper, "Inference and
Relighting").

For every masked camera pixel the model predicts a footprint from its input tile (the six HF
PSP frames around it); each footprint, weighted by the projector colour sampled bilinearly at
the pixel's correspondence, is splatted into the framebuffer. Batches of P patterns are relit at
once (the footprints are computed once for all of them).

Memory is bounded by the band, never the image: the footprints of one band of ``band_rows`` rows
exist at a time. Peak memory is about

    band_rows * W * K^2 * 3 * 4 B          (the band's footprints)
  + P * (band_rows + K - 1) * (W + K - 1) * 3 * 4 B   (the band's output strip)
  + batch * K^2 * Cin * 4 B + the network's activations for one batch
  + P * H * W * 3 * 4 B                    (the framebuffer)

e.g. a 3000 x 3200 camera with K = 64, band_rows = 4, P = 8, batch = 256: 630 MB + 440 MB +
75 MB + activations + 920 MB. ``experiments/benchmarks/bench_relight.py`` measures it.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sssjax import splat as splat_lib, tiles as fp_extract
from sssjax.basis import project
from sssjax.lowrank import _spectra, fft_size, splat_planar, to_planar


def _predict_batch(
    predict, inputs: np.ndarray, energy: np.ndarray | None, centres: np.ndarray, *, k: int, batch: int, channels: int
) -> np.ndarray:
    """Footprints ``(n, K, K, C)`` of ``n <= batch`` pixels ``centres (n, 2)``, predicted as one
    zero-padded batch of fixed size (centres -1 in the padding) so jitted models never retrace."""
    n = len(centres)
    x_in = np.zeros((batch, k, k, inputs.shape[-1]), np.float32)
    x_in[:n] = fp_extract.crop_tiles(inputs, centres, k)
    e_in = np.zeros((batch, channels), np.float32)
    if energy is not None:
        e_in[:n] = energy[centres[:, 0], centres[:, 1]]
    c_in = np.full((batch, 2), -1, np.int64)
    c_in[:n] = centres
    return np.asarray(predict(x_in, e_in, c_in))[:n]


def relight_streamed(
    predict: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    *,
    inputs: np.ndarray,
    energy: np.ndarray | None,
    correspondence: np.ndarray,
    mask: np.ndarray,
    patterns: np.ndarray,
    k: int,
    band_rows: int = 16,
    batch: int = 512,
    progress: Callable[[int, int], None] | None = None,
    extent: jax.Array | None = None,
) -> np.ndarray:
    """Relight a view with ``P`` patterns, streaming footprints band by band.

    Args:
      predict: ``(inputs (N, K, K, Cin), energy (N, C), centres (N, 2)) -> footprints (N, K, K, C)``
        (a jitted model call, or a baseline that uses the pixel coordinates ``[y, x]``; N is always
        ``batch``: the last chunk is zero-padded, centres with -1, so shapes never change).
      inputs: ``(H, W, Cin)`` the HF input image (:func:`sssjax.tiles.hf_input_image`).
      energy: ``(H, W, C)`` measured energy per pixel in model units, or None (raw models).
      correspondence: ``(H, W, 2)``; mask: ``(H, W)`` the pixels to relight.
      patterns: ``(P, Hp, Wp, C)`` linear projector images.
      extent: ``(H, W)`` camera pixel sides in projector px for box projector pixels
        (:func:`sssjax.splat.projector_light`), or None (bilinear).

    Returns ``(P, H, W, C)`` float32 relit images (in the model's units).
    """
    h, w, _ = inputs.shape
    if correspondence.shape != (h, w, 2) or mask.shape != (h, w):
        raise ValueError(
            f"correspondence {correspondence.shape} / mask {mask.shape} do not match inputs {inputs.shape}"
        )
    patterns = jnp.asarray(patterns, jnp.float32)
    if patterns.ndim != 4:
        raise ValueError(f"patterns must be (P, Hp, Wp, C), got {patterns.shape}")
    p, c = patterns.shape[0], patterns.shape[-1]
    frame = np.zeros((p, h + k - 1, w, c), np.float32)  # rows offset by K // 2
    corr = np.where(mask[..., None], np.asarray(correspondence), np.nan).astype(np.float32)
    ext = None if extent is None else np.asarray(extent, np.float32)
    for r0 in range(0, h, band_rows):
        rows = min(band_rows, h - r0)
        band_mask = np.zeros((band_rows, w), bool)
        band_mask[:rows] = mask[r0 : r0 + rows]
        yx = np.argwhere(band_mask)
        tiles = np.zeros((band_rows * w, k, k, c), np.float32)
        for s in range(0, len(yx), batch):
            chunk = yx[s : s + batch]
            out = _predict_batch(predict, inputs, energy, chunk + [r0, 0], k=k, batch=batch, channels=c)
            tiles[chunk[:, 0] * w + chunk[:, 1]] = out
        band_ext = None if ext is None else _band(ext, r0, band_rows, fill=1.0)
        weights = splat_lib.projector_light(patterns, _band(corr, r0, band_rows, fill=np.nan), band_ext, fill=0.0)
        strip = splat_lib.splat_rows(jnp.asarray(tiles.reshape(band_rows, w, k, k, c)), weights)
        frame[:, r0 : r0 + band_rows + k - 1] += np.asarray(strip)[:, : min(band_rows + k - 1, h + k - 1 - r0)]
        if progress is not None:
            progress(r0 + rows, h)
    return frame[:, k // 2 : k // 2 + h]


def _band(x: np.ndarray, r0: int, band_rows: int, *, fill: float) -> jax.Array:
    """Rows ``r0 : r0 + band_rows`` of the host array ``x``, filled with ``fill`` past its last row:
    cut on the host, so every band has one shape and no eager op compiles per band."""
    out = np.full((band_rows,) + x.shape[1:], fill, np.float32)
    part = x[r0 : r0 + band_rows]
    out[: len(part)] = part
    return jnp.asarray(out)


def relight_unstreamed(
    footprints: jax.Array, correspondence: jax.Array, mask: jax.Array, patterns: jax.Array
) -> jax.Array:
    """Reference: all footprints ``(H, W, K, K, C)`` at once through the public splat."""
    corr = jnp.where(mask[..., None], correspondence, jnp.nan)
    weights = splat_lib.sample_projector(patterns, corr, fill=0.0)
    return splat_lib.splat(jnp.where(mask[:, :, None, None, None], footprints, 0.0), weights)


def make_model_predict(predict_fn: Callable, params) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Wrap ``sssjax.train.make_predict``'s ``predict(params, inputs, energy)`` for streaming."""
    jitted = jax.jit(predict_fn)
    return lambda x, e, centres: jitted(params, jnp.asarray(x), jnp.asarray(e))


def _masked_laplacian(x: jax.Array, m: jax.Array) -> jax.Array:
    """``G^T G x`` for the 4-neighbour differences of ``x (H, W, C)`` between pixels both in ``m``
    ``(H, W, 1)``: the graph Laplacian of the mask (symmetric, positive semi-definite)."""
    out = jnp.zeros_like(x)
    for axis in (0, 1):
        n = x.shape[axis]
        a, b = (lambda v: lax.slice_in_dim(v, 0, n - 1, axis=axis)), (lambda v: lax.slice_in_dim(v, 1, n, axis=axis))
        d = (b(x) - a(x)) * (a(m) * b(m))
        pad = [(0, 0)] * x.ndim
        pad[axis] = (1, 0)
        out = out + jnp.pad(d, pad)  # + d at the later pixel
        pad[axis] = (0, 1)
        out = out - jnp.pad(d, pad)  # - d at the earlier pixel
    return out


@functools.partial(jax.jit, static_argnames=("iterations", "solver"))
def energy_gains(
    footprints: jax.Array,
    weights: jax.Array,
    frames: jax.Array,
    mask: jax.Array,
    *,
    damping: float = 0.01,
    smoothness: float = 0.0,
    iterations: int = 15,
    where: jax.Array | None = None,
    solver: str = "pcg",
) -> jax.Array:
    """Per-pixel, per-channel gains ``g (H, W, C)`` that make predicted footprints reproduce the
    view's own captures (docs/fidelity.md, "Energy from the view's captures").

    Solves ``min_g sum_e ||splat(g F, w_e) - E_e||^2 + lam ||g - 1||^2 + mu sum_{x~x'} ||g_x - g_x'||^2``
    (``lam``, ``mu`` relative to the mean of ``A^T A``'s diagonal; ``x~x'`` 4-neighbours both in
    ``mask``) by conjugate gradients on the normal equations, on captures every view has (the
    white frame, the HF PSP frames): the network predicts shapes from its tile, the captures fix
    how much light each pixel sends. ``splat(g F, w) = splat(F, g w)``, so the operator is the
    splat in its weights and its adjoint the gather (:mod:`sssjax.splat`). The captures are
    noisy; ``mu > 0`` makes neighbouring gains agree, so the gains average that noise instead of
    copying it into every relit image (docs/fidelity.md has the ablation).

    Args:
      footprints: ``(H, W, K, K, C)`` predicted footprints (zero off ``mask``).
      weights: ``(E, H, W, C)`` the captures' patterns at each pixel's correspondence.
      frames: ``(E, H, W, C)`` the captures, black subtracted, in the footprints' units and colour basis.
      mask: ``(H, W)`` bool, the pixels whose gains are solved (others keep 1).
      where: optional ``(H, W)`` bool, the pixels whose residual counts (default: every pixel).
        The object mask: outside it the captures hold the background's own light, which no
        object footprint explains and which the gains of the object's rim would otherwise copy.
      solver: ``"pcg"`` conjugate gradients preconditioned by the normal operator's diagonal
        (Jacobi: bright and dim pixels converge alike; 15 iterations are within 0.05 dB of 60
        plain ones, docs/fidelity.md "A faster refinement"), or ``"cg"`` (the reference).

    Returns ``(H, W, C)`` gains, clipped to ``[0, 4]``.
    """
    m = mask[None, :, :, None].astype(footprints.dtype)
    w = 1.0 if where is None else where[None, :, :, None].astype(footprints.dtype)

    def fwd(g):
        return splat_lib.splat(footprints, weights * (g[None] * m)) * w

    def adj(r):
        return jnp.sum(splat_lib.gather(footprints, r * w) * weights * m, axis=0)

    diag = jnp.sum(weights**2, axis=0) * jnp.sum(footprints**2, axis=(2, 3)) * m[0]
    return _solve_gains(
        fwd,
        adj,
        frames * w,
        mask,
        damping=damping,
        smoothness=smoothness,
        iterations=iterations,
        diagonal=_solver_diagonal(solver, diag),
    )


@functools.partial(jax.jit, static_argnames=("iterations", "solver", "mesh"))
def energy_gains_lowrank(
    coeffs: jax.Array,
    basis: jax.Array,
    weights: jax.Array,
    frames: jax.Array,
    mask: jax.Array,
    *,
    damping: float = 0.01,
    smoothness: float = 0.0,
    iterations: int = 15,
    where: jax.Array | None = None,
    solver: str = "pcg",
    mesh: jax.sharding.Mesh | None = None,
) -> jax.Array:
    """:func:`energy_gains` of low-rank footprints, coefficients ``(H, W, R', C)`` in ``basis``
    ``(R', K, K, C)``: the same problem with the splat as FFT convolutions
    (:func:`sssjax.lowrank.splat_lowrank`) and its adjoint by ``jax.linear_transpose``, so no
    ``(H, W, K, K, C)`` footprint array exists (a full-resolution view). ``solver`` as there: the
    diagonal is ``sum_e w_e(x)^2 ||a(x)||^2 + lam + mu deg(x)`` (the basis is orthonormal).
    ``mesh``: the captures split over its devices (:func:`frame_mesh`, :func:`over_frames`; the
    arguments placed on it by :func:`on_mesh`), else all on one. Returns ``(H, W, C)``."""

    region = where is not None  # else every pixel's residual counts (no weight at all)

    def solve(weights, frames, coeffs, mask, where, total):
        m = mask[None, :, :, None].astype(coeffs.dtype)
        w = where[None, :, :, None].astype(coeffs.dtype) if region else 1.0
        a = to_planar(jnp.where(mask[..., None, None], coeffs, 0.0))  # once, not in every CG step

        def fwd(g):
            return splat_planar(a, basis, weights * (g[None] * m)) * w

        part = _adjoint(fwd, jnp.ones(frames.shape[1:], coeffs.dtype))
        # The normal operator's diagonal without the damping terms (added in _solve_gains).
        diag = total(jnp.sum(weights**2, axis=0)) * jnp.sum(jnp.transpose(a, (2, 3, 0, 1)) ** 2, axis=2) * m[0]
        return _solve_gains(
            fwd,
            lambda r: total(part(r)),
            frames * w,
            mask,
            damping=damping,
            smoothness=smoothness,
            iterations=iterations,
            diagonal=_solver_diagonal(solver, diag),
        )

    return over_frames(solve, weights, frames, (coeffs, mask, where if region else mask), mesh)


FRAMES = "frames"  # the mesh axis the captures are split over (frame_mesh)


def frame_mesh(devices: int | None = None) -> jax.sharding.Mesh | None:
    """A one-axis mesh (:data:`FRAMES`) of the first ``devices`` local devices (default all of
    them) over which the image-wide solves split the view's captures (``mesh`` of
    :func:`energy_gains_lowrank` and :func:`refine_coefficients_lowrank`), or None for one
    device. On a CPU the devices are :mod:`sssjax.hostdevices`' (one per core): one solve's FFTs
    keep about 1.4 of two cores busy, split over both nearly two (docs/measurements.md)."""
    n = len(jax.local_devices()) if devices is None else int(devices)
    if not 1 <= n <= len(jax.local_devices()):
        raise ValueError(f"devices={devices!r}: expected 1 to the {len(jax.local_devices())} local devices")
    return None if n == 1 else jax.sharding.Mesh(np.array(jax.local_devices()[:n]), (FRAMES,))


def on_mesh(mesh: jax.sharding.Mesh | None, *arrays: Any) -> tuple[Any, ...]:
    """``arrays`` replicated over ``mesh``'s devices (where a solve on it reads them), or on the
    default device (:func:`on_default_device`) for ``mesh=None``."""
    if mesh is None:
        return tuple(on_default_device(a) for a in arrays)
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return tuple(jax.device_put(a, rep) for a in arrays)


def over_frames(
    solve: Callable[..., jax.Array],
    weights: jax.Array,
    frames: jax.Array,
    rest: tuple[jax.Array, ...],
    mesh: jax.sharding.Mesh | None,
) -> jax.Array:
    """``solve(weights, frames, *rest, total)`` of the captures ``weights, frames (E, H, W, C)``,
    where ``total`` sums a per-pixel quantity over the frames that ``solve`` holds: on one device
    the identity; on ``mesh`` each device holds ``ceil(E / n)`` of the frames (the last padded with
    frames of zero weight and zero light, which add nothing to any sum) and ``total`` is the psum
    over the devices. ``solve``'s result (replicated) is returned."""
    if mesh is None:
        return solve(weights, frames, *rest, lambda x: x)
    pad = [(0, -weights.shape[0] % mesh.size)] + [(0, 0)] * (weights.ndim - 1)
    weights, frames = jnp.pad(weights, pad), jnp.pad(frames, pad)
    spec, rep = jax.sharding.PartitionSpec(FRAMES), jax.sharding.PartitionSpec()

    def local(w, f, *r):
        return solve(w, f, *r, lambda x: lax.psum(x, FRAMES))

    fn = jax.shard_map(local, mesh=mesh, in_specs=(spec, spec) + (rep,) * len(rest), out_specs=rep, check_vma=False)
    return fn(weights, frames, *rest)


def on_default_device(x) -> jax.Array:
    """``x`` (a host array or a device array) placed on the first device, ``jax.devices()[0]``,
    where the single-device relight and refinement run. Their compiled programs are keyed by
    their arguments' placement: a map given as NumPy for one view and as a device array for the
    next compiled each program twice."""
    return jax.device_put(x, jax.devices()[0])


@functools.partial(jax.jit, static_argnames=("solver", "mesh"))
def refine_coefficients_lowrank(
    coeffs: jax.Array,
    basis: jax.Array,
    weights: jax.Array,
    frames: jax.Array,
    mask: jax.Array,
    *,
    damping: float = 0.03,
    iterations: int = 15,
    solver: str = "pcg",
    mesh: jax.sharding.Mesh | None = None,
) -> jax.Array:
    """Coefficients ``a + d`` whose footprints reproduce the view's own captures, the prediction
    ``a`` as the prior (docs/fidelity.md, "Energy and shapes from the view's captures"):

        min_d  sum_e || m (splat(a + d, w_e) - E_e) ||^2 + lam ||d||^2

    (``lam`` relative to the mean absolute value of ``A^T A 1`` per coefficient; ``m`` the object mask, the only pixels
    compared and refined), by conjugate gradients on the normal equations, the splat as FFT
    convolutions (:func:`sssjax.lowrank.splat_planar`) and its adjoint by ``jax.linear_transpose``.
    Where :func:`energy_gains_lowrank` fixes how much light each pixel sends, this also moves the
    split between the basis components (how far the light scatters): the PSP fringes of every
    period probe each footprint's spectrum at their frequency, which is what a network predicting
    from the six highest-frequency frames gets least right.

    Args:
      coeffs: ``(H, W, R', C)`` predicted coefficients in ``basis (R', K, K, C)``.
      weights: ``(E, H, W, C)`` the captures' patterns at each pixel's correspondence.
      frames: ``(E, H, W, C)`` the captures, black subtracted, in the coefficients' units and colour basis.
      mask: ``(H, W)`` bool, the object's pixels.
      solver: ``"pcg"`` conjugate gradients preconditioned by the normal operator's stationary
        part (:func:`fringe_preconditioner`): the same minimiser in fewer iterations (15 are within
        0.01 dB of 60 plain ones on the demo's size; docs/fidelity.md, "A faster refinement"), or
        ``"cg"`` plain conjugate gradients (the reference).
      iterations: (preconditioned) conjugate-gradient steps; traced, not static, so the target
        fit's solves (``data.target_fit``, 15 steps) and the inference's (``relight.iterations``)
        share one compiled program per shape.
      mesh: the captures split over its devices (:func:`frame_mesh`, :func:`over_frames`; the
        arguments placed on it by :func:`on_mesh`), else all on one.

    Returns ``(H, W, R', C)`` (unchanged off ``mask``).
    """

    if solver not in ("cg", "pcg"):
        raise ValueError(f"solver={solver!r}: expected 'cg' or 'pcg'")

    def solve(weights, frames, coeffs, mask, total):
        m = mask[None, :, :, None].astype(coeffs.dtype)
        sel = mask[:, :, None, None].astype(coeffs.dtype)
        wm = weights * m

        def fwd(d):
            return splat_planar(to_planar(d * sel), basis, wm) * m

        part = _adjoint(fwd, jnp.zeros_like(coeffs))

        def adj(r):
            return total(part(r))

        b = frames * m - fwd(coeffs)
        diag = jnp.sum(jnp.abs(adj(fwd(jnp.ones_like(coeffs) * sel)))) / jnp.maximum(
            jnp.sum(sel) * coeffs.shape[2] * coeffs.shape[3], 1.0
        )
        lam = damping * diag

        def normal(x):
            return adj(fwd(x)) + lam * x * sel

        if solver == "cg":
            return coeffs + _cg(normal, adj(b), iterations) * sel
        precond = fringe_preconditioner(basis, weights, mask, lam, total=total)
        return coeffs + _pcg(normal, adj(b), lambda r: precond(r * sel) * sel, iterations) * sel

    return over_frames(solve, weights, frames, (coeffs, mask), mesh)


def fringe_preconditioner(
    basis: jax.Array,
    weights: jax.Array,
    mask: jax.Array,
    lam: jax.Array,
    *,
    total: Callable[[jax.Array], jax.Array] = lambda x: x,
) -> Callable:
    """An approximate inverse of :func:`refine_coefficients_lowrank`'s normal operator
    ``N = sum_e W_e B^T M B W_e + lam`` (``W_e`` the pattern's weights at each pixel, ``B`` the
    basis convolutions, ``M`` the mask), by FFT.

    Split each capture's weights over the mask into their mean and the rest: the mean's part is
    ``mu_e^2 B^T B``, a convolution, diagonal in frequency as the rank-one ``b(k) b(k)^H`` over the
    basis terms (``b_r(k)`` the basis tile's spectrum); the fringes' part moves the spectrum by the
    fringe frequency, and, over the many periods and both directions, is taken as flat, the
    weights' variance ``s_e^2`` times the (orthonormal) basis's identity. Per channel and frequency

        P(k) = alpha b(k) b(k)^H + (beta + lam) I,   alpha = sum_e mu_e^2,  beta = sum_e s_e^2,

    inverted in closed form (Sherman-Morrison). Symmetric positive definite, so conjugate gradients
    preconditioned by it minimise the same objective; it costs ``2 R'`` FFTs per channel, against
    the operator's ``2 E (R' + 1)``.

    Args:
      basis: ``(R', K, K, C)`` the footprint basis.
      weights: ``(E, H, W, C)`` the captures' patterns at each pixel's correspondence.
      mask: ``(H, W)`` bool, the pixels solved for.
      lam: the Tikhonov weight of the normal operator.
      total: sums over the frames other devices hold (:func:`over_frames`); the identity for all.

    Returns ``apply(v (H, W, R', C)) -> (H, W, R', C)``.
    """

    h, w = mask.shape
    k = basis.shape[1]
    shape = (fft_size(h + k), fft_size(w + k))
    spec = _spectra(basis, shape)  # (R', C, Hp, Wf)
    m = mask[None, :, :, None].astype(weights.dtype)
    n = jnp.maximum(jnp.sum(m), 1.0)
    mean = jnp.sum(weights * m, axis=(1, 2)) / n  # (E, C)
    var = jnp.maximum(jnp.sum(weights**2 * m, axis=(1, 2)) / n - mean**2, 0.0)
    alpha = total(jnp.sum(mean**2, axis=0))[:, None, None]  # (C, 1, 1)
    gamma = total(jnp.sum(var, axis=0))[:, None, None] + lam
    power = jnp.sum(jnp.abs(spec) ** 2, axis=0)  # (C, Hp, Wf)
    denom = gamma + alpha * power

    def apply(v):
        vf = jnp.fft.rfft2(jnp.transpose(v, (2, 3, 0, 1)), s=shape)  # (R', C, Hp, Wf)
        t = jnp.sum(spec * vf, axis=0) / denom
        uf = (vf - alpha * jnp.conj(spec) * t) / gamma
        u = jnp.fft.irfft2(uf, s=shape)[..., :h, :w]
        return jnp.transpose(u, (2, 3, 0, 1)).astype(v.dtype)

    return apply


def residual_region(choice: str, mask: jax.Array | None, *, key: str) -> jax.Array | None:
    """The ``where`` of :func:`energy_gains` for a config's ``choice``: ``"object"`` the object
    ``mask`` (outside it the captures hold the background's own light, which no object footprint
    explains; docs/fidelity.md, "The object's rim"), ``"all"`` None (every pixel); anything else
    is an error naming the config ``key``."""
    if choice not in ("object", "all"):
        raise ValueError(f"{key}={choice!r}: expected 'object' or 'all'")
    return mask if choice == "object" else None


def _adjoint(fwd: Callable, like: jax.Array) -> Callable:
    """The adjoint of the linear map ``fwd`` at inputs shaped like ``like`` (``jax.linear_transpose``)."""
    transpose = jax.linear_transpose(fwd, like)
    return lambda r: transpose(r)[0]


def _pcg(normal: Callable, rhs: jax.Array, precond: Callable, iterations: int | jax.Array) -> jax.Array:
    """``iterations`` preconditioned conjugate-gradient steps on ``normal(x) = rhs`` from ``x = 0``
    (``precond`` symmetric positive definite, an approximate inverse of ``normal``). ``iterations``
    may be traced (a ``while`` loop then; a Python int runs the same steps as a ``scan``)."""
    x = jnp.zeros_like(rhs)
    z = precond(rhs)
    rz = jnp.vdot(rhs, z)

    def step(_, state):
        x, r, p, rz = state
        q = normal(p)
        pq = jnp.vdot(p, q)
        alpha = jnp.where(pq > 0, rz / jnp.where(pq > 0, pq, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * q
        z = precond(r)
        rz_new = jnp.vdot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z + beta * p, rz_new

    x, _, _, _ = lax.fori_loop(0, iterations, step, (x, rhs, z, rz))
    return x


def _cg(normal: Callable, rhs: jax.Array, iterations: int | jax.Array) -> jax.Array:
    """``iterations`` conjugate-gradient steps on ``normal(x) = rhs`` from ``x = 0``: :func:`_pcg`
    with the identity as preconditioner (the same arithmetic, step for step)."""
    return _pcg(normal, rhs, lambda r: r, iterations)


def _solver_diagonal(solver: str, diag: jax.Array) -> jax.Array | None:
    """The gains' Jacobi diagonal for ``solver="pcg"``, None (plain CG) for ``"cg"``."""
    if solver not in ("cg", "pcg"):
        raise ValueError(f"solver={solver!r}: expected 'cg' or 'pcg'")
    return diag if solver == "pcg" else None


def _solve_gains(fwd, adj, frames, mask, *, damping, smoothness, iterations, diagonal=None):
    """Conjugate gradients on ``(A^T A + lam + mu L) d = A^T (E - A 1)`` for ``g = 1 + d``
    (:func:`energy_gains`), ``A`` given by ``fwd`` / ``adj``; ``diagonal`` ``(H, W, C)``, that of
    ``A^T A``: preconditioned by the whole operator's diagonal (Jacobi)."""
    m = mask[None, :, :, None].astype(frames.dtype)
    ones = jnp.ones(frames.shape[1:], frames.dtype)
    b = frames - fwd(ones)  # solve for d = g - 1, damped towards 0
    diag = jnp.sum(adj(fwd(ones)) * ones) / jnp.maximum(jnp.sum(m) * frames.shape[-1], 1.0)
    lam, mu = damping * diag, smoothness * diag

    def normal(x):
        return adj(fwd(x)) + lam * x + mu * _masked_laplacian(x, m[0])

    if diagonal is None:
        x = _cg(normal, adj(b), iterations)
    else:
        degree = _degree(m[0])
        inv = 1.0 / (diagonal + lam + mu * degree)
        x = _pcg(normal, adj(b), lambda r: r * inv, iterations)
    return jnp.clip(jnp.where(mask[..., None], 1.0 + x, 1.0), 0.0, 4.0)


def _degree(m: jax.Array) -> jax.Array:
    """The diagonal of :func:`_masked_laplacian`'s operator: each pixel's count of 4-neighbours
    both in ``m`` ``(H, W, 1)``."""
    pad = jnp.pad(m, ((1, 1), (1, 1), (0, 0)))
    n = pad[:-2, 1:-1] + pad[2:, 1:-1] + pad[1:-1, :-2] + pad[1:-1, 2:]
    return n * m


def predict_footprints(
    predict: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    *,
    inputs: np.ndarray,
    energy: np.ndarray | None,
    mask: np.ndarray,
    k: int,
    batch: int = 512,
) -> np.ndarray:
    """Every masked pixel's footprint ``(H, W, K, K, C)`` (zero elsewhere), in fixed-size batches
    (the predictor signature of :func:`relight_streamed`). For views that fit in memory."""
    h, w, _ = inputs.shape
    yx = np.argwhere(mask)
    out = np.zeros((h, w, k, k, 3 if energy is None else energy.shape[-1]), np.float32)
    for s in range(0, len(yx), batch):
        chunk = yx[s : s + batch]
        out[chunk[:, 0], chunk[:, 1]] = _predict_batch(
            predict, inputs, energy, chunk, k=k, batch=batch, channels=out.shape[-1]
        )
    return out


def tile_coefficient_map(
    predict: Callable[[Any, jax.Array, jax.Array], jax.Array],
    params: Any,
    basis: jax.Array,
    *,
    inputs: np.ndarray,
    energy: np.ndarray,
    mask: np.ndarray,
    k: int,
    batch: int = 512,
) -> jax.Array:
    """A tile model's coefficient map ``(H, W, R', C)``: every masked pixel's predicted footprint
    projected onto the orthonormal ``basis (R', K, K, C)`` (:func:`sssjax.basis.project`), zero
    elsewhere; what :func:`sssjax.lowrank.relight_lowrank` relights by FFT convolutions. Only the
    part of each footprint outside the basis is lost.

    All on the device, in one jitted call: the masked pixels in fixed-size chunks of ``batch``
    (``lax.map``), each chunk's ``K x K`` crops of ``inputs (H, W, Cin)`` cut with
    ``dynamic_slice`` (as :func:`sssjax.tiles.crop_tiles`: centred at ``K // 2``, zero
    outside), predicted by ``predict(params, crops, energy at the pixels)``
    (:func:`sssjax.train.make_predict`), projected and scattered into the map. The host sends the
    image and the pixel list; no ``(H, W, K, K, C)`` array exists.
    """
    yx = np.argwhere(mask).astype(np.int32)
    chunks = max(1, -(-len(yx) // batch))
    centres = np.zeros((chunks * batch, 2), np.int32)
    centres[: len(yx)] = yx
    valid = np.arange(chunks * batch) < len(yx)
    return _tile_map(
        predict,
        params,
        jnp.asarray(basis, jnp.float32),
        jnp.asarray(inputs, jnp.float32),
        jnp.asarray(energy, jnp.float32),
        jnp.asarray(centres.reshape(chunks, batch, 2)),
        jnp.asarray(valid.reshape(chunks, batch)),
        k=k,
    )


@functools.partial(jax.jit, static_argnums=0, static_argnames="k")
def _tile_map(predict, params, basis, inputs, energy, centres, valid, *, k: int):

    c = k // 2
    padded = jnp.pad(inputs, ((c, k - c - 1), (c, k - c - 1), (0, 0)))

    def chunk(args):
        yx, ok = args
        crops = jax.vmap(lambda p: lax.dynamic_slice(padded, (p[0], p[1], 0), (k, k, padded.shape[-1])))(yx)
        fp = predict(params, crops, energy[yx[:, 0], yx[:, 1]])
        return project(fp, basis) * ok[:, None, None]

    coeffs = lax.map(chunk, (centres, valid))  # (chunks, batch, R', C)
    flat = centres.reshape(-1, 2)
    out = jnp.zeros(inputs.shape[:2] + coeffs.shape[-2:], jnp.float32)
    return out.at[flat[:, 0], flat[:, 1]].add(coeffs.reshape((-1,) + coeffs.shape[-2:]))


def support_box(mask: np.ndarray, *, margin: int = 0, multiple: int = 16) -> tuple[slice, slice]:
    """The rows and columns ``(slice, slice)`` of ``mask``'s ``(H, W)`` bounding box grown by
    ``margin`` px on every side, each side's length rounded up to a multiple of ``multiple`` (so
    views of one size compile few shapes) and the box kept inside the image. The whole image where
    ``mask`` is empty.

    The image-wide solves (:func:`energy_gains_lowrank`, :func:`refine_coefficients_lowrank`,
    :func:`energy_gains`) read and write only the mask's pixels and compare their light where it
    lands: inside the mask (the object residual) or within ``K // 2`` of it (every pixel's,
    ``margin = K // 2``). On the box their FFTs are exact convolutions still (padded by ``K``), so
    the box gives the same minimiser at the cost of its area instead of the image's
    (docs/measurements.md, "The refinement on the object's box")."""
    m = np.asarray(mask, bool)
    h, w = m.shape
    if not m.any():
        return slice(0, h), slice(0, w)

    def round_up(n: int) -> int:
        return -(-n // multiple) * multiple

    rows, cols = (fp_extract.grown_span(m.any(axis=axis), margin, round_up) for axis in (1, 0))
    return rows, cols
