"""Footprint datasets on disk (docs/design.md, "Footprint dataset and runs").

A dataset folder::

    dataset.json    K, channels, target_scale, views (name, object, view, session), dtype, count
    inputs.npy      (N, K, K, Cin)  float16/float32, the HF PSP tiles (camera units)
    targets.npy     (N, K, K, 3)    float16/float32, footprint tiles * target_scale
    coords.npy      (N, 2) int32    [y, x] camera pixel
    view_id.npy     (N,) int16      index into dataset.json "views"
    object_id.npy   (N,) int16      index into dataset.json "objects"
    light.npy       (N, 3) float32  2A at the pixel (light measured in the HF frames)
    jacobian.npy    (N,) float32    |det d pi / d x|

Arrays are memory-mapped for training; :meth:`FootprintDataset.batches` yields shuffled batches
read row-sorted from the maps, so memory is bounded by the batch. Splits
(:func:`make_split`) are computed from the config at load time: the paper's random 85:15, or
spatially blocked (neighbouring pixels share most of their tiles, so a random split leaks), plus
held-out views and objects.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from sssjax.io.space import DiskSpaceError, check_space

FORMAT = "sssjax-footprints/1"
ARRAYS = ("inputs", "targets", "coords", "view_id", "object_id", "light", "jacobian")
TRAIN, TEST, HELDOUT_VIEW, HELDOUT_OBJECT = 0, 1, 2, 3
SPLIT_NAMES = {"train": TRAIN, "test": TEST, "heldout_view": HELDOUT_VIEW, "heldout_object": HELDOUT_OBJECT}


class DatasetError(ValueError):
    """A dataset folder is missing or inconsistent; the message names the file."""


DTYPES = ("float16", "float32")  # the tile arrays' storage types (integers would truncate them to 0)
# Per view (V, H, W, ...), written with consistent targets: the dense predictor's training data.
DENSE_ARRAYS = ("dense_inputs", "dense_coeffs", "dense_mask", "dense_light")
# The evaluation's cache of oracle fits (sssjax.jobs.evaluate.cached_oracle_coefficients): derived
# from the dataset's sessions and fit, so a re-extraction drops it with the old dataset.
ORACLE_CACHE = "oracle"
DATASET_FILES = set(f"{a}.npy" for a in ARRAYS + DENSE_ARRAYS) | {"dataset.json", "basis.npy", ORACLE_CACHE}


def _stage(out: Path, suffix: str) -> Path:
    return out.parent / f".{out.name}.{suffix}"


def _reserve(path: Path) -> None:
    """Allocate a memory-mapped file's blocks now: on a full disk this is an OSError here, not a
    SIGBUS when a page of the map is written later."""
    fd = os.open(path, os.O_RDWR)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as e:
        if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):  # filesystems without it
            raise
    finally:
        os.close(fd)


def _write_stage(stage: Path, parts, views, *, k: int, dtype: str, target_scale: float, extra, files, n: int) -> None:
    """Write the dataset's arrays and ``dataset.json`` into ``stage`` (:func:`write_dataset`)."""
    stage.mkdir(parents=True)
    objects = sorted({v["object"] for v in views})
    cin = parts[0]["inputs"].shape[-1]
    c = parts[0]["targets"].shape[-1]
    shapes = {
        "inputs": ((n, k, k, cin), dtype),
        "targets": ((n, k, k, c), dtype),
        "coords": ((n, 2), "int32"),
        "view_id": ((n,), "int16"),
        "object_id": ((n,), "int16"),
        "light": ((n, c), "float32"),
        "jacobian": ((n,), "float32"),
    }
    maps = {
        name: np.lib.format.open_memmap(stage / f"{name}.npy", mode="w+", dtype=dt, shape=shape)
        for name, (shape, dt) in shapes.items()
    }
    for name in maps:
        _reserve(stage / f"{name}.npy")
    start = 0
    for i, (p, v) in enumerate(zip(parts, views)):
        m = len(p["coords"])
        sl = slice(start, start + m)
        maps["inputs"][sl] = p["inputs"]
        maps["targets"][sl] = p["targets"] * target_scale
        maps["coords"][sl] = p["coords"]
        maps["view_id"][sl] = i
        maps["object_id"][sl] = objects.index(v["object"])
        maps["light"][sl] = p["light"]
        maps["jacobian"][sl] = p["jacobian"]
        start += m
    for m in maps.values():
        m.flush()
    del maps
    for name, arr in (files or {}).items():
        np.save(stage / f"{name}.npy", arr)
    meta = {
        "format": FORMAT,
        "k": k,
        "count": n,
        "in_channels": cin,
        "channels": c,
        "dtype": dtype,
        "target_scale": target_scale,
        "target_units": "target_scale x camera irradiance (normalised sensor units) per unit projector light",
        "views": [dict(v, count=len(p["coords"])) for p, v in zip(parts, views)],
        "objects": objects,
    }
    meta.update(extra or {})
    (stage / "dataset.json").write_text(json.dumps(meta, indent=2) + "\n")
    for f in stage.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def check_dataset_folder(out: str | os.PathLike) -> None:
    """Refuse ``out`` as an extraction's destination unless it is absent, empty or a dataset an
    earlier extraction wrote (a ``dataset.json`` of this format and only dataset files): the swap
    replaces the folder whole, so anything else in it would be lost. Cheap: called before the fit."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise DatasetError(f"{out}: exists and is not a folder; give a dataset folder")
        other = sorted(p.name for p in out.iterdir() if p.name not in DATASET_FILES)
        if other:
            raise DatasetError(
                f"{out}: not a dataset folder (holds {other[:5]}); extract into a new or empty "
                "folder, or into an earlier dataset to replace it"
            )
        held = sorted(p.name for p in out.iterdir())
        try:
            ours = json.loads((out / "dataset.json").read_text()).get("format") == FORMAT
        except (OSError, ValueError, AttributeError):  # absent, not JSON, or not an object
            ours = False
        if held and not ours:
            raise DatasetError(
                f"{out}: holds {held[:5]} but no {FORMAT} dataset.json, so sssjax did not write it; extract "
                "into a new or empty folder, or into an earlier dataset to replace it"
            )


def write_dataset(
    out: str | os.PathLike,
    parts: Sequence[dict[str, np.ndarray]],
    views: Sequence[dict[str, Any]],
    *,
    k: int,
    target_scale: float,
    dtype: str = "float16",
    extra: dict[str, Any] | None = None,
    files: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write views' extracted arrays (see :func:`sssjax.tiles.extract_view`) as one dataset.

    ``views[i]`` describes ``parts[i]`` (name, object, view, session); ``files`` are further
    arrays stored as ``NAME.npy`` (the target basis). The dataset is built in a sibling folder
    ``.NAME.partial`` (arrays streamed into ``.npy`` memory maps view by view, ``dataset.json``
    last) and swapped in whole at the end, so an interrupted or failed extraction never touches a
    dataset already at ``out``: the old folder moves to ``.NAME.previous`` for the instant of the
    swap (:class:`FootprintDataset` reads it from there if the process died in between).
    """
    out = Path(out)
    if dtype not in DTYPES:
        raise DatasetError(f"dtype (--dtype) must be one of {DTYPES}, got {dtype!r}")
    check_dataset_folder(out)
    n = sum(len(p["coords"]) for p in parts)
    if n == 0:
        raise DatasetError(f"{out}: no pixel has both a valid correspondence and a dot capture; nothing to write")
    stage = _stage(out, "partial")
    if stage.exists():
        shutil.rmtree(stage)  # left by an extraction that was killed
    item = np.dtype(dtype).itemsize
    cin, c = parts[0]["inputs"].shape[-1], parts[0]["targets"].shape[-1]
    need = n * (item * k * k * (cin + c) + 64) + sum(int(a.nbytes) for a in (files or {}).values())
    try:
        check_space(out, need, what="the new dataset", largest_file=n * item * k * k * max(cin, c))
    except DiskSpaceError as e:
        raise DatasetError(f"{e}; the dataset already there (if any) is unchanged") from e
    try:
        _write_stage(stage, parts, views, k=k, dtype=dtype, target_scale=target_scale, extra=extra, files=files, n=n)
    except OSError as e:  # a full disk (or a file-size limit): the old dataset stays, the stage goes
        shutil.rmtree(stage, ignore_errors=True)
        raise DatasetError(
            f"{out}: writing the new dataset failed ({e.strerror or e}; it needs about {need / 2**20:.0f} MiB "
            f"in {out.parent}); the dataset already there (if any) is unchanged"
        ) from e
    previous = _stage(out, "previous")
    if previous.exists():
        shutil.rmtree(previous)
    if out.exists():
        os.rename(out, previous)
    os.rename(stage, out)
    if previous.exists():
        shutil.rmtree(previous)
    return out


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """How pixels are split (see the module docstring). Views are named "object/view"."""

    kind: str = "blocked"  # "random" (the paper's 85:15) or "blocked"
    test_fraction: float = 0.15
    block: int = 0  # blocked: block size in camera px (0 = 2 K)
    seed: int = 0
    heldout_views: tuple[str, ...] = ()
    heldout_objects: tuple[str, ...] = ()
    # Held out like heldout_views (label HELDOUT_VIEW); the evaluation reports them apart as the
    # views every default is chosen on.
    validation_views: tuple[str, ...] = ()


def make_split(
    meta: dict[str, Any], coords: np.ndarray, view_id: np.ndarray, object_id: np.ndarray, config: SplitConfig
) -> np.ndarray:
    """Split label per sample ``(N,)`` int8: TRAIN, TEST, HELDOUT_VIEW or HELDOUT_OBJECT."""
    if config.kind not in ("random", "blocked"):
        raise DatasetError(f"split kind must be 'random' or 'blocked', got {config.kind!r}")
    names = [v["name"] for v in meta["views"]]
    for v in (*config.heldout_views, *config.validation_views):
        if v not in names:
            raise DatasetError(f"held-out view {v!r} is not in the dataset (views: {names})")
    for o in config.heldout_objects:
        if o not in meta["objects"]:
            raise DatasetError(f"held-out object {o!r} is not in the dataset (objects: {meta['objects']})")
    rng = np.random.default_rng(config.seed)
    n = len(coords)
    label = np.zeros(n, np.int8)
    if config.kind == "random":
        label[rng.random(n) < config.test_fraction] = TEST
    else:
        block = config.block or 2 * int(meta["k"])
        by, bx = coords[:, 0] // block, coords[:, 1] // block
        key = (view_id.astype(np.int64) * 100003 + by) * 100003 + bx
        uniq, inv = np.unique(key, return_inverse=True)
        label[(rng.random(len(uniq)) < config.test_fraction)[inv]] = TEST
    held_v = np.isin(view_id, [names.index(v) for v in (*config.heldout_views, *config.validation_views)])
    held_o = np.isin(object_id, [meta["objects"].index(o) for o in config.heldout_objects])
    label[held_v] = HELDOUT_VIEW
    label[held_o] = HELDOUT_OBJECT
    return label


def _check_finite_sample(arr: np.ndarray, path: Path, rows: int = 512) -> None:
    """An error naming the file if a sample of ``rows`` rows (evenly spaced, the first and the last
    included) of a float array holds NaN or infinity: found when the dataset is opened, not steps
    into training. Cheap on a memory-mapped array (reads ``rows`` rows)."""
    if not np.issubdtype(arr.dtype, np.floating) or len(arr) == 0:
        return
    idx = np.unique(np.linspace(0, len(arr) - 1, min(rows, len(arr))).astype(np.int64))
    sample = np.asarray(arr[idx])
    bad = ~np.isfinite(sample)
    if bad.any():
        row = int(idx[np.argmax(bad.reshape(len(idx), -1).any(axis=1))])
        kind = "NaN" if np.isnan(sample).any() else "infinite"
        raise DatasetError(f"{path}: {kind} values (row {row} among them); re-extract the dataset")


class FootprintDataset:
    """A memory-mapped footprint dataset folder."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        previous = _stage(self.root, "previous")
        if not (self.root / "dataset.json").is_file() and (previous / "dataset.json").is_file():
            self.root = previous  # a re-extraction died between its two renames: the old dataset
        meta_path = self.root / "dataset.json"
        if not meta_path.is_file():
            raise DatasetError(f"{meta_path}: missing (run `sssjax extract` first, or it was interrupted)")
        try:
            self.meta = json.loads(meta_path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DatasetError(f"{meta_path}: not valid JSON ({e})") from e
        if not isinstance(self.meta, dict):
            raise DatasetError(f"{meta_path}: expected a JSON object, got {type(self.meta).__name__}")
        if self.meta.get("format") != FORMAT:
            raise DatasetError(f"{meta_path}: unknown format {self.meta.get('format')!r}, expected {FORMAT!r}")
        for key in ("k", "count", "views", "in_channels", "channels", "target_scale"):
            if key not in self.meta:
                raise DatasetError(f"{meta_path}: missing {key!r} (not a complete sssjax dataset)")
        for v in self.meta["views"]:  # a dataset moved together with its sessions still finds them
            rel = v.get("session_relative")
            if rel and not Path(v["session"]).exists() and (Path(meta_path).parent / rel).exists():
                v["session"] = str((Path(meta_path).parent / rel).resolve())
        self.arrays: dict[str, np.ndarray] = {}
        for name in ARRAYS:
            path = self.root / f"{name}.npy"
            if not path.is_file():
                raise DatasetError(f"{path}: missing array of the dataset")
            try:
                arr = np.load(path, mmap_mode="r")
            except ValueError as e:
                raise DatasetError(f"{path}: unreadable ({e})") from e
            if len(arr) != self.meta["count"]:
                raise DatasetError(f"{path}: {len(arr)} rows, dataset.json says {self.meta['count']}")
            if name in ("inputs", "targets") and arr.shape[1:3] != (int(self.meta["k"]),) * 2:
                raise DatasetError(
                    f"{path}: tiles of {arr.shape[1]}x{arr.shape[2]}, dataset.json says k={self.meta['k']}"
                )
            _check_finite_sample(arr, path)
            self.arrays[name] = arr

    def __len__(self) -> int:
        return int(self.meta["count"])

    def has_basis(self) -> bool:
        """Whether the dataset stores a footprint basis (consistent targets do, crop targets not)."""
        return (self.root / "basis.npy").is_file()

    def basis(self) -> np.ndarray:
        """The footprint basis ``(R', K, K, C)`` the consistent targets were fitted in."""
        path = self.root / "basis.npy"
        if not path.is_file():
            raise DatasetError(f"{path}: missing; the dataset has no footprint basis (extract with consistent targets)")
        return np.load(path)

    def dense(self) -> dict[str, np.ndarray]:
        """Every view's dense maps, memory-mapped: ``dense_inputs (V, H, W, Cin)`` (the HF input
        image), ``dense_coeffs (V, H, W, R', C)`` (the dot-consistent footprints of every fitted
        pixel in the basis, target units), ``dense_mask (V, H, W)`` (the fitted pixels) and
        ``dense_light (V, H, W, C)`` (the measured light, 2A - black, target units)."""
        out = {}
        for name in DENSE_ARRAYS:
            path = self.root / f"{name}.npy"
            if not path.is_file():
                kind = self.meta.get("targets", "crop")
                raise DatasetError(
                    f"{path}: missing; the dense predictor trains on the coefficient maps that "
                    "`sssjax extract` writes with consistent targets ("
                    + (
                        f"this dataset has {kind} targets: train the tile model, model.name='attention_unet' "
                        "with model.norm='group', or extract consistent targets)"
                        if kind != "consistent"
                        else "re-extract the dataset)"
                    )
                )
            out[name] = np.load(path, mmap_mode="r")
            if len(out[name]) != len(self.meta["views"]):
                raise DatasetError(f"{path}: {len(out[name])} views, dataset.json lists {len(self.meta['views'])}")
            _check_finite_sample(out[name], path, rows=len(out[name]))
        return out

    def dense_data(self, labels: np.ndarray, split: SplitConfig, *, crop: int, seed: int, margin: int = 0) -> DenseData:
        """The dense predictor's training crops of this dataset (:class:`DenseData`)."""
        return DenseData(self, labels, split, crop=crop, seed=seed, margin=margin)

    @property
    def k(self) -> int:
        return int(self.meta["k"])

    def split(self, config: SplitConfig) -> np.ndarray:
        return make_split(
            self.meta,
            np.asarray(self.arrays["coords"]),
            np.asarray(self.arrays["view_id"]),
            np.asarray(self.arrays["object_id"]),
            config,
        )

    def take(self, indices: np.ndarray, names: Sequence[str] = ("inputs", "targets")) -> dict[str, np.ndarray]:
        """Rows ``indices`` of the named arrays as float32 (read in sorted order from the maps)."""
        idx = np.asarray(indices)
        order = np.argsort(idx, kind="stable")
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        out = {}
        for n in names:
            rows = self.arrays[n][idx[order]]
            out[n] = np.asarray(rows[inv], np.float32 if rows.dtype.kind == "f" else rows.dtype)
        return out

    def batches(
        self,
        indices: np.ndarray,
        batch_size: int,
        *,
        seed: int,
        epoch: int,
        names: Sequence[str] = ("inputs", "targets"),
        drop_last: bool = True,
    ) -> Iterator[dict[str, np.ndarray]]:
        """Shuffled batches of ``indices``; the order is a pure function of ``(seed, epoch)`` so a
        resumed run sees the same batches."""
        rng = np.random.default_rng([seed, epoch])
        perm = np.asarray(indices)[rng.permutation(len(indices))]
        stop = len(perm) - (len(perm) % batch_size if drop_last else 0)
        for s in range(0, stop, batch_size):
            chunk = perm[s : s + batch_size]
            if len(chunk):
                yield self.take(chunk, names)


class DenseData:
    """The dense predictor's training data: crops of the training views' HF images and
    coefficient maps (:meth:`sssjax.io.dataset.FootprintDataset.dense`), with a weight of 1 on
    every fitted pixel outside the test blocks (the split of the tile samples, carried over: a
    block holding a test sample is left out whole) and 0 elsewhere; held-out views take no part.

    ``batch(step)`` is a pure function of ``(seed, step)``: a resumed run sees the same crops.
    """

    def __init__(self, ds, labels: np.ndarray, split, *, crop: int, seed: int, margin: int = 0):
        dense = ds.dense()
        self.inputs = np.asarray(dense["dense_inputs"], np.float32)
        self.coeffs = np.asarray(dense["dense_coeffs"], np.float32)
        self.light = np.asarray(dense["dense_light"], np.float32)
        weight = np.asarray(dense["dense_mask"], bool).copy()
        v, h, w = weight.shape
        if not 1 <= crop <= min(h, w):
            raise ValueError(f"config data.dense.crop={crop}: expected 1 to the views' {min(h, w)} pixels")
        coords = np.asarray(ds.arrays["coords"], np.int64)
        view_id = np.asarray(ds.arrays["view_id"], np.int64)
        block = split.block or 2 * ds.k
        for vi in range(v):
            mine = view_id == vi
            if np.any(labels[mine] > TEST):  # a held-out view or object
                weight[vi] = False
                continue
            test = coords[mine & (labels == TEST)]
            if split.kind == "blocked":
                for by, bx in {(int(y) // block, int(x) // block) for y, x in test}:
                    weight[vi, by * block : (by + 1) * block, bx * block : (bx + 1) * block] = False
            else:
                weight[vi, test[:, 0], test[:, 1]] = False
        self.weight = weight.astype(np.float32)
        self.pixels = np.argwhere(weight)  # (N, 3) [view, y, x]
        if len(self.pixels) == 0:
            raise ValueError("the dense predictor has no training pixel (every view held out or in the test split)")
        if not 0 <= margin < (crop + 1) // 2:
            raise ValueError(f"config data.dense.margin={margin}: expected 0 to less than half the crop ({crop})")
        self.crop, self.seed, self.margin = int(crop), int(seed), int(margin)

    def mean_coeffs(self, *, relative: bool = False) -> np.ndarray:
        """``(R', C)`` mean coefficients of the training pixels (``relative``: per unit of the
        measured light, over pixels that received light)."""
        v, y, x = self.pixels.T
        a = self.coeffs[v, y, x]
        if not relative:
            return a.mean(axis=0)
        light = self.light[v, y, x][:, None, :]  # (N, 1, C)
        lit = light > 1e-3 * max(float(light.max()), 1e-30)
        return np.where(lit, a / np.where(lit, light, 1.0), 0.0).sum(0) / np.maximum(lit.sum(0), 1)

    def batch(self, step: int, size: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, step])
        _, h, w = self.weight.shape
        s = self.crop
        m = self.margin
        pick = self.pixels[rng.integers(0, len(self.pixels), size)]
        off = rng.integers(m, s - m, (size, 2))
        y0 = np.clip(pick[:, 1] - off[:, 0], 0, h - s)
        x0 = np.clip(pick[:, 2] - off[:, 1], 0, w - s)
        iy = y0[:, None] + np.arange(s)  # (B, S)
        ix = x0[:, None] + np.arange(s)
        v = pick[:, 0, None, None]
        yy, xx = iy[:, :, None], ix[:, None, :]
        weight = self.weight[v, yy, xx]
        if m:
            # Pixels within `margin` of a crop edge that cuts the image saw less context than they
            # will in a whole view: not supervised (at the image's own edges the context is the same).
            r = np.arange(s)
            cut_y = ((r[None] < m) & (y0[:, None] > 0)) | ((r[None] >= s - m) & (y0[:, None] + s < h))
            cut_x = ((r[None] < m) & (x0[:, None] > 0)) | ((r[None] >= s - m) & (x0[:, None] + s < w))
            weight = weight * ~(cut_y[:, :, None] | cut_x[:, None, :])
        return {
            "inputs": self.inputs[v, yy, xx],
            "coeffs": self.coeffs[v, yy, xx],
            "weight": weight,
            "light": self.light[v, yy, xx],
        }
