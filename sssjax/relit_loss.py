"""The end-to-end relit-image loss (issue "relit-image loss"; paper, "Inference and Relighting").

Relighting renders a camera image from the predicted footprints by splatting
(docs/design.md, "Light transport and footprints"):

    C[y] = sum_x F_x[y - x + K//2] * P(pi(x))

Every frame a session captured under a known projector pattern is such a relit image: the
relight captures and the PSP fringe frames themselves. The relit-image loss predicts the
footprints of every pixel that reaches a random ``crop x crop`` window, splats them under the
session's patterns and compares the result with the captured frames there (minus the black
frame, in the dataset's target units). Gradients reach the network through :func:`sssjax.splat.splat`
(its VJP is the adjoint ``gather``). Because it needs no dot captures it also serves for
self-supervised adaptation to a new view (:mod:`sssjax.jobs.adapt`).

Geometry of one crop with top-left ``(y0, x0)``: pixel ``x`` sends light to rows
``x - K//2 .. x + K-1-K//2``, so the pixels that reach the crop are the *region*: the crop grown
by ``lo = K-1-K//2`` rows/columns before and ``hi = K//2`` after (``R = crop + K - 1`` pixels a
side; zero padded, i.e. masked out, beyond the image). Splatting the region's footprints gives
the crop's complete rendering (every contributing pixel is inside the region). Each region
pixel's ``K x K`` input tile (centre ``K//2``, the convention of :func:`sssjax.tiles.crop_tiles`)
is cut inside jit from the input image zero padded by ``K-1``.

The loss is a squared error summed over the crop's *object* pixels (decoded object mask),
patterns and channels, divided by ``crop^2 P C``: off-object pixels (the table) have no
footprints in the model (their footprints are set to zero), so their captured light cannot be
explained and is not compared. Crops are drawn uniformly among the top-left positions whose
window holds at least one object pixel.

Units: the model predicts footprints in target units (``target_scale`` x camera units per unit
projector light, ``dataset.json``); captured frames are camera units, so the loader subtracts
the mean black frame (ambient) and multiplies by ``target_scale``. The projector's colour
cross-talk makes captured != relit exactly; the loss lets the model absorb it (the dot targets
contain it too).

Everything here is pure JAX; :mod:`sssjax.jobs.relit_views` reads and decodes sessions into :class:`RelitView`.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sssjax.lowrank import splat_lowrank
from sssjax.models.dense import apply_dense, depth_factor
from sssjax.splat import splat

SEQUENCES = ("psp_hf", "relight", "calib", "dots")

Predict = Callable[[Any, jax.Array, jax.Array], jax.Array]


class DenseRelit(NamedTuple):
    """A dense predictor for the relit-image loss (:mod:`sssjax.models.dense`): the region's
    coefficient map comes from one pass of ``model`` over the region's input window grown by
    ``halo`` pixels of context a side, aligned to the net's pooling grid as the whole-view pass
    is (:func:`region_coefficients`), and is rendered by
    FFT convolutions in ``basis`` (:func:`sssjax.lowrank.splat_lowrank`), as ``sssjax relight``
    does. ``relative``: the model predicts coefficients per unit of the measured light."""

    model: Any
    basis: jax.Array  # (R', K, K, C)
    relative: bool = False
    halo: int = 8


class RelitView(NamedTuple):
    """One view's data for the relit-image loss (all ``jnp`` arrays, a pytree).

    Fields:
      inputs: ``(H, W, Cin)`` the six HF PSP frames as one image
        (:func:`sssjax.tiles.hf_input_image`), camera units: the network input.
      energy: ``(H, W, C)`` the light measured at each pixel in the HF frames
        (``2A - black``) times ``target_scale``: the energy the ``energy_*`` parameterisations use.
      mask: ``(H, W)`` bool, the decoded object mask; other pixels have zero footprints.
      weights: ``(P, H, W, C)`` each pattern sampled at the pixel's correspondence,
        ``P(pi(x))``, 0 where the correspondence is invalid.
      captured: ``(P, H, W, C)`` the captured frames minus the mean black frame, times
        ``target_scale`` (model units).
    """

    inputs: jax.Array
    energy: jax.Array
    mask: jax.Array
    weights: jax.Array
    captured: jax.Array


# ----------------------------------------------------------------------------- validation


def check_view(view: RelitView, *, name: str = "view") -> tuple[int, int, int, int, int]:
    """Return ``(P, H, W, Cin, C)`` of a view, or raise a ValueError naming the bad field."""
    if not isinstance(view, RelitView):
        raise ValueError(f"{name}: expected a RelitView, got {type(view).__name__}")
    if jnp.ndim(view.inputs) != 3:
        raise ValueError(f"{name}.inputs: expected (H, W, Cin), got shape {jnp.shape(view.inputs)}")
    h, w, cin = jnp.shape(view.inputs)
    if jnp.ndim(view.weights) != 4:
        raise ValueError(f"{name}.weights: expected (P, H, W, C), got shape {jnp.shape(view.weights)}")
    p, hw_, ww_, c = jnp.shape(view.weights)
    if (hw_, ww_) != (h, w):
        raise ValueError(f"{name}.weights: spatial size {(hw_, ww_)} differs from inputs' {(h, w)}")
    if p < 1:
        raise ValueError(f"{name}.weights: the view has no patterns (P = 0)")
    if jnp.shape(view.captured) != (p, h, w, c):
        raise ValueError(f"{name}.captured: expected shape {(p, h, w, c)} like weights, got {jnp.shape(view.captured)}")
    if jnp.shape(view.energy) != (h, w, c):
        raise ValueError(f"{name}.energy: expected shape {(h, w, c)}, got {jnp.shape(view.energy)}")
    if jnp.shape(view.mask) != (h, w):
        raise ValueError(f"{name}.mask: expected shape {(h, w)}, got {jnp.shape(view.mask)}")
    return p, h, w, cin, c


def _check_crop(crop: int, k: int, h: int, w: int, name: str) -> None:
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k: expected a footprint size >= 1, got {k!r}")
    if not isinstance(crop, (int, np.integer)) or crop < 1:
        raise ValueError(f"crop: expected a crop size >= 1 pixel, got {crop!r}")
    if crop > min(h, w):
        raise ValueError(
            f"crop: a {crop} x {crop} crop is larger than {name}'s {h} x {w} image; use crop <= {min(h, w)}"
        )


# ----------------------------------------------------------------------------- crops


def sample_crop(key: jax.Array, mask: jax.Array, *, crop: int) -> jax.Array:
    """A random crop's top-left ``(2,) int32 [y0, x0]``, uniform over the positions whose
    ``crop x crop`` window holds at least one object pixel (over all positions if none does).

    Args:
      key: PRNG key.
      mask: ``(H, W)`` bool object mask.
      crop: window size, ``<= min(H, W)``.
    """
    h, w = jnp.shape(mask)
    _check_crop(crop, 1, h, w, "mask")
    m = jnp.asarray(mask, jnp.float32)
    s = jnp.pad(jnp.cumsum(jnp.cumsum(m, 0), 1), ((1, 0), (1, 0)))  # integral image
    count = s[crop:, crop:] - s[:-crop, crop:] - s[crop:, :-crop] + s[:-crop, :-crop]
    ok = count > 0.5
    logits = jnp.where(ok | ~jnp.any(ok), 0.0, -jnp.inf).ravel()
    i = jax.random.categorical(key, logits)
    nx = w - crop + 1
    return jnp.stack([i // nx, i % nx]).astype(jnp.int32)


def _window_tiles(window: jax.Array, r: int, k: int) -> jax.Array:
    """``(r + K - 1, r + K - 1, Cin)`` window -> ``(r * r, K, K, Cin)`` tiles; tile ``(i, j)`` is
    ``window[i:i + K, j:j + K]`` (one gather; the inputs need no gradient)."""
    idx = jnp.arange(r)[:, None] + jnp.arange(k)[None, :]
    tiles = window[idx[:, None, :, None], idx[None, :, None, :]]  # (r, r, K, K, Cin)
    return tiles.reshape(r * r, k, k, window.shape[-1])


def region_footprints(
    params: Any, predict: Predict, view: RelitView, origin: jax.Array, *, k: int, crop: int
) -> tuple[jax.Array, jax.Array]:
    """Footprints and pattern weights of every pixel that reaches a crop (module docstring).

    Args:
      params: network parameters for ``predict``.
      predict: ``predict(params, inputs (B, K, K, Cin), energy (B, C)) -> (B, K, K, C)``
        (:func:`sssjax.train.make_predict`), footprints in target units.
      view: a :class:`RelitView`.
      origin: ``(2,)`` int top-left ``[y0, x0]`` of the crop (may be traced).
      k: footprint size K; crop: the crop size.

    Returns:
      ``footprints (R, R, K, K, C)`` (zero off the object and beyond the image) and
      ``weights (P, R, R, C)`` of the region, ``R = crop + K - 1``; region pixel ``(i, j)`` is
      camera pixel ``(y0 - lo + i, x0 - lo + j)``, ``lo = K - 1 - K//2``.
    """
    p, h, w, cin, c = check_view(view)
    _check_crop(crop, k, h, w, "view")
    lo, hi = k - 1 - k // 2, k // 2
    r = crop + k - 1
    origin = jnp.asarray(origin, jnp.int32)
    y0, x0, z = origin[0], origin[1], jnp.int32(0)
    # Padded so that the region (and its pixels' input tiles) start at index (y0, x0).
    inputs = jnp.pad(view.inputs, ((k - 1, k - 1), (k - 1, k - 1), (0, 0)))
    window = lax.dynamic_slice(inputs, (y0, x0, z), (r + k - 1, r + k - 1, cin))
    tiles = _window_tiles(window, r, k)
    pad = ((lo, hi), (lo, hi))
    energy = lax.dynamic_slice(jnp.pad(view.energy, pad + ((0, 0),)), (y0, x0, z), (r, r, c))
    mask = lax.dynamic_slice(jnp.pad(jnp.asarray(view.mask, bool), pad), (y0, x0), (r, r))
    weights = lax.dynamic_slice(jnp.pad(view.weights, ((0, 0),) + pad + ((0, 0),)), (z, y0, x0, z), (p, r, r, c))
    fp = predict(params, tiles, energy.reshape(r * r, c))
    fp = jnp.where(mask.reshape(r * r, 1, 1, 1), fp, 0.0)
    return fp.reshape(r, r, k, k, c), weights


def region_coefficients(
    params: Any, dense: DenseRelit, view: RelitView, origin: jax.Array, *, k: int, crop: int
) -> tuple[jax.Array, jax.Array]:
    """:func:`region_footprints` for a dense predictor: the coefficient map ``(R, R, R', C)`` of
    the region (zero off the object and beyond the image) and its weights ``(P, R, R, C)``,
    predicted in one pass over a window holding the region and ``dense.halo`` pixels of context a
    side (zero beyond the image). The window starts at a multiple of the U-Net's pooling factor in
    camera coordinates, as every band of the whole-view pass does
    (:func:`sssjax.models.dense.apply_dense_banded`): the net is not shift-equivariant by less."""

    p, h, w, cin, c = check_view(view)
    _check_crop(crop, k, h, w, "view")
    lo, hi = k - 1 - k // 2, k // 2
    r, m, f = crop + k - 1, int(dense.halo), depth_factor(dense.model)
    size = -(-(r + 2 * m + f - 1) // f) * f  # static: holds the context whatever the alignment
    before = lo + m + f  # padding so that every window start is inside the padded image
    origin = jnp.asarray(origin, jnp.int32)
    y0, x0, z = origin[0], origin[1], jnp.int32(0)
    cy, cx = y0 - lo - m, x0 - lo - m  # camera position of the context's first pixel (may be < 0)
    ay, ax = jnp.floor_divide(cy, f) * f, jnp.floor_divide(cx, f) * f  # aligned window start
    ctx = ((before, size + f), (before, size + f), (0, 0))
    window = lax.dynamic_slice(jnp.pad(view.inputs, ctx), (ay + before, ax + before, z), (size, size, cin))
    light = None
    if dense.relative:
        light = lax.dynamic_slice(jnp.pad(view.energy, ctx), (ay + before, ax + before, z), (size, size, c))[None]
    a = apply_dense(dense.model, params, window[None], basis_size=dense.basis.shape[0], light=light)[0]
    a = lax.dynamic_slice(a, (cy - ay + m, cx - ax + m, z, z), (r, r) + a.shape[2:])
    pad = ((lo, hi), (lo, hi))
    mask = lax.dynamic_slice(jnp.pad(jnp.asarray(view.mask, bool), pad), (y0, x0), (r, r))
    weights = lax.dynamic_slice(jnp.pad(view.weights, ((0, 0),) + pad + ((0, 0),)), (z, y0, x0, z), (p, r, r, c))
    return jnp.where(mask[:, :, None, None], a, 0.0), weights


def crop_relit_loss(
    params: Any,
    predict: Predict,
    view: RelitView,
    origin: jax.Array,
    *,
    k: int,
    crop: int,
    patterns: jax.Array | None = None,
    dense: DenseRelit | None = None,
) -> jax.Array:
    """The relit-image loss of one crop: object-masked squared error of the splatted rendering.

    ``sum over object pixels y of the crop, patterns p, channels c of
    (splat(F_R, w_R)[p, y, c] - captured[p, y, c])^2 / (crop^2 P C)`` with ``F_R`` the region's
    predicted footprints (:func:`region_footprints`): the mean over the crop with off-object
    pixels counting zero, so every object pixel weighs the same however many object pixels
    share its crop (dividing by the object-pixel count instead would overweight the few pixels
    of crops at the object's rim, where the unmodelled table light is largest).

    Args:
      params, predict, view, k, crop: as :func:`region_footprints`.
      origin: ``(2,)`` int top-left ``[y0, x0]``, ``0 <= y0 <= H - crop`` (clamped otherwise).
      patterns: optional ``(n,)`` int indices of the patterns to use (default all ``P``).
      dense: a :class:`DenseRelit` instead of ``predict`` (which is then not used): the region's
        coefficient map rendered by FFT convolutions (:func:`region_coefficients`).

    Returns:
      scalar float32; differentiable in ``params`` (through ``splat``'s VJP or the FFTs).
    """
    p, h, w, _, c = check_view(view)
    _check_crop(crop, k, h, w, "view")
    origin = jnp.clip(jnp.asarray(origin, jnp.int32), 0, jnp.array([h - crop, w - crop], jnp.int32))
    if patterns is not None:
        patterns = jnp.asarray(patterns, jnp.int32)
        view = view._replace(weights=view.weights[patterns], captured=view.captured[patterns])
        p = patterns.shape[0]
    lo = k - 1 - k // 2
    if dense is None:
        fp, weights = region_footprints(params, predict, view, origin, k=k, crop=crop)
        rendered = splat(fp, weights)
    else:
        a, weights = region_coefficients(params, dense, view, origin, k=k, crop=crop)
        rendered = splat_lowrank(a, jnp.asarray(dense.basis, a.dtype), weights)
    rendered = rendered[:, lo : lo + crop, lo : lo + crop]
    y0, x0, z = origin[0], origin[1], jnp.int32(0)
    captured = lax.dynamic_slice(view.captured, (z, y0, x0, z), (p, crop, crop, c))
    mask = lax.dynamic_slice(jnp.asarray(view.mask, bool), (y0, x0), (crop, crop))
    sq = jnp.where(mask[None, :, :, None], jnp.square(rendered - captured), 0.0)
    return jnp.sum(sq) / (crop * crop * p * c)


def relit_loss(
    params: Any,
    predict: Predict,
    view: RelitView,
    key: jax.Array,
    *,
    k: int,
    crop: int = 16,
    patterns_per_step: int | None = None,
    dense: DenseRelit | None = None,
) -> jax.Array:
    """The relit-image loss on a random crop (issue "relit-image loss"; paper "Inference and
    Relighting": footprints weighted by the bilinearly sampled projector colour, splatted).

    The crop is drawn by :func:`sample_crop`; with ``patterns_per_step`` a random subset of that
    many patterns (without replacement) is compared, otherwise all ``P``.

    Args:
      params: network parameters; predict: ``predict(params, inputs, energy) -> footprints``.
      view: a :class:`RelitView`; key: PRNG key (crop position, pattern subset).
      k: footprint size K; crop: crop size (``<= min(H, W)``).
      patterns_per_step: ``1 <= n <= P`` or None.
      dense: a dense predictor instead of ``predict`` (:func:`crop_relit_loss`).

    Returns:
      scalar; see :func:`crop_relit_loss`.
    """
    p, h, w, _, _ = check_view(view)
    _check_crop(crop, k, h, w, "view")
    if patterns_per_step is not None and not 1 <= int(patterns_per_step) <= p:
        raise ValueError(f"patterns_per_step: expected 1..{p} (the view's patterns) or None, got {patterns_per_step}")
    k_crop, k_pat = jax.random.split(key)
    origin = sample_crop(k_crop, view.mask, crop=crop)
    patterns = None
    if patterns_per_step is not None and int(patterns_per_step) < p:
        patterns = jax.random.permutation(k_pat, p)[: int(patterns_per_step)]
    return crop_relit_loss(params, predict, view, origin, k=k, crop=crop, patterns=patterns, dense=dense)


def make_relit_term(
    views: Sequence[RelitView],
    *,
    k: int,
    crop: int = 16,
    patterns_per_step: int | None = None,
    dense: DenseRelit | None = None,
) -> Callable[[Any, Predict, Any, jax.Array], jax.Array]:
    """The relit-image loss as a training term: ``term(params, predict, batch, key) -> scalar``
    for ``sssjax.jobs.train.train_and_evaluate(extra_terms={"relit": term})`` (``batch`` is unused).

    Each call picks one view uniformly at random (from ``key``) and returns
    :func:`relit_loss` on a random crop of it. Views of equal shapes are stacked and indexed
    (one trace); views of different shapes go through ``lax.switch`` (one branch each).

    Args:
      views: one or more :class:`RelitView`; k, crop, patterns_per_step, dense: as :func:`relit_loss`
        (with ``dense`` the term's ``predict`` argument is not used).
    """
    views = list(views)
    if not views:
        raise ValueError("views: expected at least one RelitView")
    shapes = []
    for i, v in enumerate(views):
        p, h, w, cin, c = check_view(v, name=f"views[{i}]")
        _check_crop(crop, k, h, w, f"views[{i}]")
        if patterns_per_step is not None and not 1 <= int(patterns_per_step) <= p:
            raise ValueError(
                f"patterns_per_step: expected 1..{p} (views[{i}] has {p} patterns) or None, got {patterns_per_step}"
            )
        shapes.append(jax.tree.map(jnp.shape, tuple(v)))
    if dense is not None and (jnp.ndim(dense.basis) != 4 or dense.basis.shape[1:3] != (k, k)):
        raise ValueError(f"dense.basis: expected (R', {k}, {k}, C) for K = {k}, got {jnp.shape(dense.basis)}")
    loss = functools.partial(relit_loss, k=k, crop=crop, patterns_per_step=patterns_per_step, dense=dense)

    if len(views) == 1:
        (view,) = views

        def term(params, predict, batch, key):
            return loss(params, predict, view, key)

        return term

    if all(s == shapes[0] for s in shapes):
        stacked = jax.tree.map(lambda *a: jnp.stack(a), *views)

        def term(params, predict, batch, key):
            k_view, k_loss = jax.random.split(key)
            i = jax.random.randint(k_view, (), 0, len(views))
            return loss(params, predict, jax.tree.map(lambda a: a[i], stacked), k_loss)

        return term

    def term(params, predict, batch, key):
        k_view, k_loss = jax.random.split(key)
        i = jax.random.randint(k_view, (), 0, len(views))
        branches = [functools.partial(lambda v, pr, kk: loss(pr, predict, v, kk), v) for v in views]
        return lax.switch(i, branches, params, k_loss)

    return term


# ----------------------------------------------------------------------------- full relighting


def pixel_tiles(inputs: jax.Array, coords: jax.Array, *, k: int) -> jax.Array:
    """``K x K`` tiles of ``inputs (H, W, Cin)`` centred (at ``K//2``) on ``coords (N, 2) [y, x]``,
    zero outside the image: ``(N, K, K, Cin)``, as :func:`sssjax.tiles.crop_tiles`."""
    lo, hi = k // 2, k - 1 - k // 2
    padded = jnp.pad(jnp.asarray(inputs), ((lo, hi), (lo, hi), (0, 0)))
    ar = jnp.arange(k)
    return padded[coords[:, 0, None, None] + ar[None, :, None], coords[:, 1, None, None] + ar[None, None, :]]


@functools.partial(jax.jit, static_argnames=("predict", "k"))
def _predict_pixels(params, predict, inputs, energy, coords, *, k):
    return predict(params, pixel_tiles(inputs, coords, k=k), energy[coords[:, 0], coords[:, 1]])


def predict_footprints(params: Any, predict: Predict, view: RelitView, *, k: int, chunk: int = 1024) -> jax.Array:
    """Every object pixel's predicted footprint, ``(H, W, K, K, C)`` (zero off the object).

    An eager driver (not jittable: the object pixels are listed on the host) that predicts
    ``chunk`` pixels per jitted call (the last chunk padded, so one compile).
    """
    _, h, w, _, c = check_view(view)
    if chunk < 1:
        raise ValueError(f"chunk: expected >= 1 pixels per call, got {chunk}")
    coords = np.argwhere(np.asarray(view.mask)).astype(np.int32)
    out = np.zeros((h * w, k, k, c), np.float32)
    n = len(coords)
    for s in range(0, n, chunk):
        part = coords[s : s + chunk]
        m = len(part)
        if m < chunk:
            part = np.concatenate([part, np.repeat(part[-1:], chunk - m, 0)])
        fp = np.asarray(_predict_pixels(params, predict, view.inputs, view.energy, jnp.asarray(part), k=k))
        out[part[:m, 0] * w + part[:m, 1]] = fp[:m]
    return jnp.asarray(out.reshape(h, w, k, k, c))


def relight_full(params: Any, predict: Predict, view: RelitView, *, k: int, chunk: int = 1024) -> jax.Array:
    """Relight the whole view under all its patterns (paper "Inference and Relighting"):
    predict every object pixel's footprint (:func:`predict_footprints`) and splat them under
    ``view.weights``. Small views only (holds all ``H * W`` footprints); the reference the
    crop loss is tested against and what adaptation is evaluated with.

    Returns:
      ``(P, H, W, C)`` in target units (compare with ``view.captured``).
    """
    fp = predict_footprints(params, predict, view, k=k, chunk=chunk)
    return splat(fp, jnp.asarray(view.weights, jnp.float32))


def take_patterns(view: RelitView, indices: Sequence[int]) -> RelitView:
    """The view restricted to the patterns ``indices`` (weights and captures)."""
    idx = jnp.asarray(np.asarray(indices, np.int32))
    return view._replace(weights=view.weights[idx], captured=view.captured[idx])
