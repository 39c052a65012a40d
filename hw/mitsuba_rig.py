"""A physically based virtual rig on Mitsuba 3: captures that sssjax's own operator did not render.

The virtual rig (:mod:`hw.simulate`) renders every capture with ``sssjax.splat``, the operator
the pipeline inverts. This rig renders them by volumetric path tracing instead (Mitsuba 3's
``volpathmis`` integrator, spectral MIS): light from a ``projector`` emitter with box pixels enters the objects
through their boundary, scatters in a homogeneous medium with measured coefficients, leaves
through the boundary (index-matched or a rough dielectric), shadows and lights the table
and the other object. The camera is a pinhole with box pixels; its radiance goes through the
same sensor model as the virtual rig's (:func:`sssjax.sim.sensor.expose`: cross-talk, shot and
read noise, 12 bits, RGGB mosaic), and the projector through the same LUT and response
(:class:`hw.virtual.VirtualProjector`). Frames are acquired by :mod:`hw.runner`, so a session is an
ordinary ``sssjax-session/1`` folder, resumable frame by frame (docs/capturing.md).

Geometry (millimetres): the table is the plane ``z = 0``; the camera looks straight down from
``distance_mm`` with a field of ``field_mm`` across its width; the projector sits ``baseline``
times the distance to the side (+x) and looks at the field's centre, its field ``projector_margin``
times wider than the camera's (1.5: a projector pixel covers about two camera pixels, as on the
paper's rig and the virtual one; a dot grid of spacing 12 keeps dots >= K = 16 px apart even on
the object sides that face the projector). Objects sit on the table.

``gt/`` holds what the renderer knows (read by :mod:`sssjax.io.ground_truth`):

    gt/gt.json           the scene, the sizes, sample counts, the exposure gain, the seed
    gt/scene/*.ply       the objects' meshes as rendered
    gt/correspondence.exr  (x_p, y_p) of each camera pixel centre's first hit, projected into the
                         projector; NaN where the projector does not see that point
    gt/lit.png, gt/mask.png  the projector sees the point / and it lies on an object (shape ids)
    gt/expected/NAME.exr  the expected capture (camera units before noise and quantisation) of
                         each relight pattern and of the flat frames (red, green, blue, white,
                         black), rendered at ``truth_spp`` samples per pixel (with the scene's
                         ``paths = "common"``: along the captures' own paths, so exactly the
                         expected capture of the transport they sample). The flat frames come
                         from one render of the white frame per channel: in RGB rendering the
                         channels are transported independently and linearly, so a flat frame of
                         emitted colour ``e`` is ``M (e * T_white)``, exactly, in expectation.

    gt/noiseless_frames.npy, .json  (with ``noiseless_frames`` and common paths) the expected
                         capture of every PSP and dot frame, as the virtual rig writes them: what
                         the evaluation's ``oracle`` ceiling is fitted to. They come from the
                         captures' own renders, kept in the render cache (``gt/renders`` unless
                         another is given), so no frame is rendered twice, resumed or not.

There are no true footprints or per-pixel Jacobians here: the evaluation's truth columns that
need them (``ceiling_truth``) are absent; the noise floor and every method's PSNR against the
expected capture are not.

Mitsuba is an optional dependency (``pip install 'sssjax[mitsuba]'``); the scalar RGB variant
(no LLVM needed) is the default, ``SSSJAX_MITSUBA_VARIANT=llvm_ad_rgb`` picks the vectorised one
(needs libLLVM >= 16 and ``DRJIT_LIBLLVM_PATH``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import jax
import numpy as np

from hw.devices import Frame
from hw.runner import Rig, acquire
from hw.virtual import VirtualProjector, sensor_frame
from sssjax import patterns, plan as plans
from sssjax.io import images
from sssjax.io.session import SessionWriter, pattern_for_record
from sssjax.sim.scene import SimConfig

# Jensen, Marschner, Levoy and Hanrahan 2001, "A Practical Model for Subsurface Light Transport",
# Table 2: reduced scattering sigma_s' and absorption sigma_a in mm^-1 (R, G, B), and the
# relative index of refraction. Rendered with an isotropic phase function (sigma_s = sigma_s').
MEDIA: dict[str, dict[str, Any]] = {
    "apple": dict(sigma_s=(2.29, 2.39, 1.97), sigma_a=(0.0030, 0.0034, 0.046), ior=1.3),
    "chicken1": dict(sigma_s=(0.15, 0.21, 0.38), sigma_a=(0.015, 0.077, 0.19), ior=1.3),
    "chicken2": dict(sigma_s=(0.19, 0.25, 0.32), sigma_a=(0.018, 0.088, 0.20), ior=1.3),
    "cream": dict(sigma_s=(7.38, 5.47, 3.15), sigma_a=(0.0002, 0.0028, 0.0163), ior=1.3),
    "ketchup": dict(sigma_s=(0.18, 0.07, 0.03), sigma_a=(0.061, 0.97, 1.45), ior=1.3),
    "marble": dict(sigma_s=(2.19, 2.62, 3.00), sigma_a=(0.0021, 0.0041, 0.0071), ior=1.5),
    "potato": dict(sigma_s=(0.68, 0.70, 0.55), sigma_a=(0.0024, 0.0090, 0.12), ior=1.3),
    "skimmilk": dict(sigma_s=(0.70, 1.22, 1.90), sigma_a=(0.0014, 0.0025, 0.0142), ior=1.3),
    "skin1": dict(sigma_s=(0.74, 0.88, 1.01), sigma_a=(0.032, 0.17, 0.48), ior=1.3),
    "skin2": dict(sigma_s=(1.09, 1.59, 1.79), sigma_a=(0.013, 0.070, 0.145), ior=1.3),
    "wholemilk": dict(sigma_s=(2.55, 3.21, 3.77), sigma_a=(0.0011, 0.0024, 0.014), ior=1.3),
}
BOUNDARIES = ("matched", "smooth", "rough")
# How a view's renders draw their light paths (MitsubaScene.paths), and the one sampler seed of
# every render with common paths.
PATHS = ("independent", "common")
COMMON_SEED = 2**28
SHAPES = ("blob", "soap", "slab", "sphere")
# The object mask of a scene on a lit table (session.json's "mask", with keep_components = the
# number of objects): a global-fraction floor and a low light floor (a strongly absorbing object,
# chicken1, is darker than the table), chosen on the validation view duo/side against gt/mask:
# IoU 0.92, against 0.20 with the defaults (docs/fidelity.md, "Physically based captures").
LIT_TABLE_MASK = {"min_global_fraction": 0.2, "light_fraction": 0.1}
# The camera's yaw of every object about its own vertical axis, per view (degrees).
VIEWS = {"front": 0.0, "side": 90.0, "back": 180.0}


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One scattering object on the table (millimetres).

    ``shape``: ``blob`` (an ellipsoid with low-frequency bumps, bust-like), ``soap`` (a rounded
    box, superellipsoid exponent 4), ``slab`` (a flat box, exponent 8, bumpy top) or ``sphere``.
    ``radii``: half-extents ``(x, y, z)``; ``bumps``: relative amplitude of the surface's random
    undulation (a fraction of the smallest radius), ``bump_freq``: its spatial frequency
    (cycles/mm); ``seed``: the bumps' phases. ``boundary``: ``matched`` (index-matched, no
    reflection) or ``rough`` dielectric (GGX ``roughness``) at the medium's IOR; ``smooth`` is
    refused: no path tracer carries a pinhole projector's light through a smooth interface.
    ``density``: a factor on the medium's coefficients (1 = the measured material)."""

    shape: str
    medium: str
    center: tuple[float, float] = (0.0, 0.0)
    radii: tuple[float, float, float] = (12.0, 9.0, 7.0)
    yaw: float = 0.0
    bumps: float = 0.0
    bump_freq: float = 0.15
    seed: int = 0
    boundary: str = "matched"
    roughness: float = 0.3
    density: float = 1.0

    def check(self, where: str) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"{where}.shape: expected one of {SHAPES}, got {self.shape!r}")
        if self.medium not in MEDIA:
            raise ValueError(f"{where}.medium: expected one of {sorted(MEDIA)}, got {self.medium!r}")
        if self.boundary not in BOUNDARIES:
            raise ValueError(f"{where}.boundary: expected one of {BOUNDARIES}, got {self.boundary!r}")
        if self.boundary == "smooth":
            # a pinhole projector is a delta light and a smooth dielectric a delta interface: no
            # path tracer connects the two, so the medium would receive no projector light at all
            raise ValueError(
                f"{where}.boundary: 'smooth' cannot be rendered (the projector's light cannot be traced"
                " through a smooth dielectric to the medium); use 'rough' with a small roughness, or 'matched'"
            )
        if len(self.radii) != 3 or min(self.radii) <= 0:
            raise ValueError(f"{where}.radii: expected three positive half-extents in mm, got {self.radii}")
        if not self.density > 0 or not 0 < self.roughness <= 1:
            raise ValueError(f"{where}: density must be > 0 and roughness in (0, 1]")


@dataclasses.dataclass(frozen=True)
class MitsubaScene:
    """A scene: objects on a diffuse table, the rig's placement, the renderer's sample counts.

    ``table``: the table's diffuse reflectance (0.35: a lit background, as a real scene's is;
    0: no table, a black background). ``defocus``: the projector's blur, a Gaussian of this many
    projector pixels (0: a sharp pinhole projector whose pixels are boxes). ``spp``: samples per
    pixel of each capture; ``truth_spp``: of the expected images in ``gt/``. ``paths``:
    ``independent`` (each render draws its own light paths: every capture carries its own Monte
    Carlo noise, and ``gt/`` is a ``truth_spp`` estimate) or ``common`` (every render of the view
    traces the same paths, :data:`COMMON_SEED` at ``spp``: the rendered image is then exactly linear
    in the emitted one, one fixed light transport, so a capture's only noise is the camera's and
    ``gt/expected`` is that transport's exact expected capture; ``truth_spp`` is ``spp``)."""

    objects: tuple[ObjectSpec, ...]
    table: float = 0.35
    distance_mm: float = 300.0
    field_mm: float = 60.0
    baseline: float = 0.2
    projector_margin: float = 1.5
    defocus: float = 0.0
    spp: int = 64
    truth_spp: int = 512
    max_depth: int = 1024
    paths: str = "independent"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "scene") -> "MitsubaScene":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
        objs = d.pop("objects", None)
        if not objs:
            raise ValueError(f"{where}.objects: expected a list of at least one object")
        specs = []
        for i, o in enumerate(objs):
            o = dict(o)
            bad = set(o) - {f.name for f in dataclasses.fields(ObjectSpec)}
            if bad:
                raise ValueError(f"{where}.objects[{i}]: unknown keys {sorted(bad)}")
            for key in ("center", "radii"):
                if key in o:
                    o[key] = tuple(float(v) for v in o[key])
            spec = ObjectSpec(**o)
            spec.check(f"{where}.objects[{i}]")
            specs.append(spec)
        scene = cls(objects=tuple(specs), **d)
        if scene.spp < 1 or scene.truth_spp < 1:
            raise ValueError(f"{where}: spp and truth_spp must be >= 1")
        if scene.paths not in PATHS:
            raise ValueError(f"{where}.paths: expected one of {PATHS}, got {scene.paths!r}")
        if scene.paths == "common":  # the truth traces the captures' own paths
            scene = dataclasses.replace(scene, truth_spp=scene.spp)
        return scene

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


# Scenes: two media per scene, different shapes. Training scenes `pair` and `duo`; `trio`, `gloss`
# and `marble` are for testing (shapes, media and boundaries that no training scene has).
SCENES: dict[str, dict[str, Any]] = {
    "pair": dict(
        objects=[
            dict(shape="blob", medium="skin1", center=(-14, 3), radii=(11, 10, 9), bumps=0.12, seed=1),
            dict(shape="soap", medium="potato", center=(14, -4), radii=(9, 13, 6), yaw=20, seed=2),
        ]
    ),
    "duo": dict(
        objects=[
            dict(shape="slab", medium="chicken1", center=(-8, -8), radii=(16, 11, 5), bumps=0.3, bump_freq=0.2, seed=3),
            dict(shape="sphere", medium="skin2", center=(14, 10), radii=(9, 9, 9), seed=4),
        ]
    ),
    "trio": dict(
        objects=[
            dict(shape="blob", medium="ketchup", center=(-12, -6), radii=(11, 13, 8), bumps=0.15, seed=5),
            dict(shape="soap", medium="skin2", center=(12, 8), radii=(13, 9, 6), yaw=-30, seed=6),
        ]
    ),
    # trio with the soap behind a rough dielectric: highlights, and the path tracer's hardest case
    # (light reaches the medium only through the rough boundary's lobe; docs/fidelity.md)
    "gloss": dict(
        objects=[
            dict(shape="blob", medium="ketchup", center=(-12, -6), radii=(11, 13, 8), bumps=0.15, seed=5),
            dict(shape="soap", medium="skin2", center=(12, 8), radii=(13, 9, 6), yaw=-30, seed=6, boundary="rough"),
        ]
    ),
    "marble": dict(
        objects=[
            dict(shape="blob", medium="marble", center=(0, 0), radii=(16, 13, 10), bumps=0.1, seed=7, density=0.5),
        ]
    ),
}


def scene_spec(name_or_file: str, **overrides: Any) -> tuple[str, MitsubaScene]:
    """A named scene (:data:`SCENES`) or a JSON file of one, with field overrides (e.g. ``spp``)."""
    if name_or_file in SCENES:
        name, d = name_or_file, SCENES[name_or_file]
    elif name_or_file.endswith(".json"):
        path = Path(name_or_file)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such scene file")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
        name = path.stem
    else:
        raise ValueError(f"unknown Mitsuba scene {name_or_file!r}; choose one of {sorted(SCENES)} or a .json file")
    d = {**d, **{k: v for k, v in overrides.items() if v is not None}}
    return name, MitsubaScene.from_dict(d, where=name)


# --- meshes ------------------------------------------------------------------------------------


def object_mesh(spec: ObjectSpec, view_yaw: float, n_lat: int = 48, n_lon: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` (mm, on the table) and triangles ``(F, 3)`` of one object in a view.

    A latitude-longitude sphere pushed out radially onto the superellipsoid
    ``|x/rx|^e + |y/ry|^e + |z/rz|^e = 1`` (e = 2, 4, 8 for blob/sphere, soap, slab), with a
    radial undulation ``1 + bumps * sum_i sin(2 pi f u_i . d + phase_i)`` of the unit direction."""
    e = {"blob": 2.0, "sphere": 2.0, "soap": 4.0, "slab": 8.0}[spec.shape]
    theta = np.linspace(0.0, math.pi, n_lat + 1)[1:-1]
    phi = np.linspace(0.0, 2 * math.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    d = np.concatenate([[[0.0, 0.0, 1.0]], d, [[0.0, 0.0, -1.0]]])
    radii = np.asarray(spec.radii, np.float64)
    s = np.sum(np.abs(d) ** e, -1) ** (-1.0 / e)
    p = d * s[:, None] * radii
    if spec.bumps > 0:
        rng = np.random.default_rng(spec.seed)
        u = rng.normal(size=(6, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        phase = rng.uniform(0, 2 * math.pi, 6)
        wave = np.sin(2 * math.pi * spec.bump_freq * (p @ u.T) + phase).mean(-1)
        if spec.shape == "slab":  # bumps on the top face only
            wave = wave * np.clip(d[:, 2], 0.0, 1.0)
        p = p * (1.0 + spec.bumps * min(radii) / np.linalg.norm(p, axis=1, keepdims=True) * wave[:, None])
    a = math.radians(spec.yaw + view_yaw)
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    p = p @ rot.T
    p[:, 2] -= p[:, 2].min() - 1e-3  # rests on the table
    p[:, :2] += np.asarray(spec.center, np.float64)
    # faces: the top fan, quads between rings, the bottom fan (outward, counter-clockwise)
    ring = lambda i: 1 + i * n_lon + np.arange(n_lon)  # noqa: E731
    faces = [np.stack([np.zeros(n_lon, int), ring(0), np.roll(ring(0), -1)], -1)]
    for i in range(n_lat - 2):
        a0, a1, b0, b1 = ring(i), np.roll(ring(i), -1), ring(i + 1), np.roll(ring(i + 1), -1)
        faces += [np.stack([a0, b0, b1], -1), np.stack([a0, b1, a1], -1)]
    last = len(p) - 1
    faces.append(np.stack([np.full(n_lon, last), np.roll(ring(n_lat - 2), -1), ring(n_lat - 2)], -1))
    return p.astype(np.float32), np.concatenate(faces).astype(np.int32)


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A binary little-endian PLY of a triangle mesh."""
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, faces
    path.write_bytes(header.encode() + np.ascontiguousarray(vertices, "<f4").tobytes() + rec.tobytes())


# --- the renderer ------------------------------------------------------------------------------


def load_mitsuba():
    """Import Mitsuba 3 and select its variant (``SSSJAX_MITSUBA_VARIANT``, default ``scalar_rgb``)."""
    try:
        import mitsuba as mi
    except ImportError:
        raise ImportError(
            "the Mitsuba renderer needs the optional extra: pip install 'sssjax[mitsuba]' (Mitsuba 3)"
        ) from None
    variant = os.environ.get("SSSJAX_MITSUBA_VARIANT", "scalar_rgb")
    if variant not in mi.variants():
        raise ValueError(f"SSSJAX_MITSUBA_VARIANT={variant!r}: this Mitsuba has {mi.variants()}")
    mi.set_variant(variant)
    return mi


@dataclasses.dataclass(frozen=True)
class RigPlacement:
    """Camera and projector poses and fields of view of a scene (world: mm, z up from the table)."""

    camera_origin: tuple[float, float, float]
    projector_origin: tuple[float, float, float]
    camera_fov: float  # degrees across the width
    projector_fov: float

    @classmethod
    def of(cls, scene: MitsubaScene) -> "RigPlacement":
        d = scene.distance_mm
        fov = 2 * math.degrees(math.atan(0.5 * scene.field_mm / d))
        b = scene.baseline * d
        half = math.atan(0.5 * scene.field_mm * scene.projector_margin / math.hypot(b, d))
        return cls((0.0, 0.0, d), (b, 0.0, d), fov, 2 * math.degrees(half))


def look_at(mi, origin: Sequence[float]):
    """The camera-to-world transform of an eye at ``origin`` looking at the field's centre, y up."""
    return mi.ScalarTransform4f().look_at(origin=list(origin), target=[0, 0, 0], up=[0, 1, 0])


def scene_dict(mi, scene: MitsubaScene, meshes: Sequence[Path], camera_shape, projector_shape, spp: int) -> dict:
    """The Mitsuba scene description (``mi.load_dict``) of a scene's objects, table and rig."""
    place = RigPlacement.of(scene)
    h, w = camera_shape
    d: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "volpathmis", "max_depth": int(scene.max_depth)},
        "camera": {
            "type": "perspective",
            "fov": place.camera_fov,
            "fov_axis": "x",
            "to_world": look_at(mi, place.camera_origin),
            "film": {"type": "hdrfilm", "width": int(w), "height": int(h), "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "projector": {
            "type": "projector",
            "fov": place.projector_fov,
            "fov_axis": "x",
            "to_world": look_at(mi, place.projector_origin),
            # irradiance 1 at the table for a unit pixel value (the projector's 1/z^2 is physical)
            "scale": float(np.sum(np.square(place.projector_origin))),
            "irradiance": projector_texture(mi, np.zeros(tuple(projector_shape) + (3,), np.float32), scene.defocus),
        },
    }
    if scene.table > 0:
        d["table"] = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().scale([4 * scene.field_mm] * 3),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [float(scene.table)] * 3}},
        }
    for i, (spec, path) in enumerate(zip(scene.objects, meshes)):
        med = MEDIA[spec.medium]
        sigma_s = np.asarray(med["sigma_s"]) * spec.density
        sigma_t = sigma_s + np.asarray(med["sigma_a"]) * spec.density
        scale = float(sigma_t.max())
        if spec.boundary == "matched":
            bsdf = {"type": "null"}
        else:
            bsdf = {"type": "roughdielectric", "distribution": "ggx", "alpha": float(spec.roughness),
                    "int_ior": float(med["ior"]), "ext_ior": 1.0}  # fmt: skip
        d[f"object{i}"] = {
            "type": "ply",
            "filename": str(path),
            "bsdf": bsdf,
            "interior": {
                "type": "homogeneous",
                "sigma_t": {"type": "rgb", "value": (sigma_t / scale).tolist()},
                "albedo": {"type": "rgb", "value": (sigma_s / sigma_t).tolist()},
                "scale": scale,
            },
        }
    return d


def projector_image(emitted: np.ndarray, defocus: float) -> np.ndarray:
    """The projector's emitted image as its bitmap texture holds it: the pixels themselves (looked
    up nearest: box pixels) when sharp; with ``defocus``, the boxes supersampled 4x and blurred by a
    Gaussian of ``defocus`` projector px (looked up bilinearly)."""
    img = np.array(emitted, np.float32, copy=True, order="C")
    if defocus > 0:
        import cv2

        img = np.repeat(np.repeat(img, 4, 0), 4, 1)
        img = np.array(cv2.GaussianBlur(img, (0, 0), 4.0 * defocus, borderType=cv2.BORDER_CONSTANT), np.float32)
    return img


def projector_texture(mi, emitted: np.ndarray, defocus: float) -> dict:
    """The projector's ``irradiance`` texture (:func:`projector_image`)."""
    filt = "bilinear" if defocus > 0 else "nearest"
    return {"type": "bitmap", "bitmap": mi.Bitmap(projector_image(emitted, defocus)), "filter_type": filt, "raw": True}


class MitsubaRenderer:
    """Renders a scene under any emitted projector image ``(Hp, Wp, 3)`` into camera radiance
    ``(H, W, 3)`` (irradiance-normalised units, before the camera's cross-talk and gain). With the
    scene's ``paths = "common"`` every render traces the same paths (the ``spp`` and ``seed``
    asked for give way to the scene's ``spp`` and :data:`COMMON_SEED`), so renders are one linear
    map of the emitted image: ``render(a) + render(b) == render(a + b)`` to float rounding.

    ``cache``: a folder for the renders of a scene with common paths, which are a function of the
    scene, its meshes, the sizes, Mitsuba's version and variant and the emitted image alone. Each is
    kept as ``CACHE/SCENE/IMAGE.npy`` (digests of those inputs), so another session of the same
    view (another sensor, a re-run) renders nothing twice."""

    def __init__(self, scene: MitsubaScene, meshes: Sequence[Path], camera_shape, projector_shape, *,
                 cache: Path | None = None):  # fmt: skip
        self.mi = load_mitsuba()
        self.scene, self.meshes = scene, list(meshes)
        self.camera_shape, self.projector_shape = tuple(camera_shape), tuple(projector_shape)
        self._loaded: dict[int, Any] = {}
        self.cache = None
        if cache is not None and scene.paths == "common":
            what = {
                "scene": scene.to_dict(),
                "meshes": [hashlib.sha1(Path(m).read_bytes()).hexdigest() for m in self.meshes],
                "shapes": [list(self.camera_shape), list(self.projector_shape)],
                "mitsuba": [self.mi.__version__, self.mi.variant()],
                "seed": COMMON_SEED,
            }
            self.cache = Path(cache) / hashlib.sha1(json.dumps(what, sort_keys=True).encode()).hexdigest()[:20]

    def _scene(self, spp: int):
        if spp not in self._loaded:
            self._loaded[spp] = self.mi.load_dict(
                scene_dict(self.mi, self.scene, self.meshes, self.camera_shape, self.projector_shape, spp)
            )
        return self._loaded[spp]

    def render(self, emitted: np.ndarray, *, spp: int, seed: int) -> np.ndarray:
        mi = self.mi
        if self.scene.paths == "common":
            spp, seed = self.scene.spp, COMMON_SEED
        image = projector_image(emitted, self.scene.defocus)
        path = None
        if self.cache is not None:
            path = self.cache / f"{hashlib.sha1(image.tobytes() + str(image.shape).encode()).hexdigest()}.npy"
            if path.is_file():
                return np.load(path)
        s = self._scene(spp)
        params = mi.traverse(s)
        params["projector.irradiance.data"] = mi.TensorXf(image)
        params.update()
        out = np.asarray(mi.render(s, seed=int(seed) & 0x7FFFFFFF), np.float32)[..., :3]
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".partial.npy")
            np.save(tmp, out)
            tmp.replace(path)
        return out

    def first_hits(self) -> dict[str, np.ndarray]:
        """Per camera pixel centre: the correspondence ``(H, W, 2)`` of its first hit projected
        into the projector (NaN where the projector does not see the point), ``lit`` and the
        object mask (the hit shape is an object)."""
        mi = self.mi
        s = self._scene(1)
        sensor = s.sensors()[0]
        place = RigPlacement.of(self.scene)
        to_proj = look_at(mi, place.projector_origin).inverse()
        hp, wp = self.projector_shape
        to_uv = mi.perspective_projection(
            mi.ScalarVector2i(wp, hp),
            mi.ScalarVector2i(wp, hp),
            mi.ScalarVector2i(0, 0),
            place.projector_fov,
            1e-4,
            1e4,
        )
        origin = np.asarray(place.projector_origin)
        h, w = self.camera_shape
        corr = np.full((h, w, 2), np.nan, np.float32)
        on_object = np.zeros((h, w), bool)
        for y in range(h):
            for x in range(w):
                ray, _ = sensor.sample_ray(
                    0.0, 0.5, mi.ScalarPoint2f((x + 0.5) / w, (y + 0.5) / h), mi.ScalarPoint2f(0.5)
                )
                si = s.ray_intersect(ray)
                if not si.is_valid():
                    continue
                p = np.asarray(si.p, np.float64)
                on_object[y, x] = si.shape.id().startswith("object")
                # the projector sees p: its ray towards p hits nothing before p
                to_p = p - origin
                dist = float(np.linalg.norm(to_p))
                back = s.ray_intersect(mi.Ray3f(mi.ScalarPoint3f(origin), mi.ScalarVector3f(to_p / dist)))
                if not back.is_valid() or abs(float(back.t) - dist) > 1e-3 * dist:
                    continue
                local = to_proj @ mi.ScalarPoint3f(p)
                if local[2] <= 0:
                    continue
                uv = to_uv @ mi.ScalarPoint3f(local)
                u, v = float(uv[0]), float(uv[1])
                if 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0:
                    corr[y, x] = (u * wp - 0.5, v * hp - 0.5)
        lit = np.isfinite(corr[..., 0])
        return {"correspondence": corr, "lit": lit, "mask": lit & on_object}


# --- the rig's devices -------------------------------------------------------------------------


class MitsubaCamera:
    """Renders what the projector emits (:class:`hw.virtual.VirtualProjector`) and exposes it with
    the virtual rig's sensor model. Identical emitted images (the black frames) share one render;
    the sensor noise is drawn per capture, from ``fold_in(key, plan index)``, and each render's
    sampler seed is its plan index, so a resumed session equals an uninterrupted one."""

    def __init__(self, renderer: MitsubaRenderer, projector: VirtualProjector, config: SimConfig, *, key, gain: float,
                 spp: int, noise: bool = True):  # fmt: skip
        from sssjax import sim

        self.renderer, self.projector, self.config = renderer, projector, config
        self.key, self.gain, self.spp, self.noise = key, float(gain), int(spp), noise
        self.count = 0
        self._cache: dict[str, np.ndarray] = {}
        self._expose = jax.jit(lambda k, irr: sim.expose(k, irr, config.sensor, noise=noise))
        self._xtalk = np.asarray(config.crosstalk, np.float32)

    def irradiance(self, emitted: np.ndarray, *, spp: int, seed: int) -> np.ndarray:
        """Camera irradiance of an emitted image: ``gain * M @ radiance``."""
        return self.gain * self.renderer.render(emitted, spp=spp, seed=seed) @ self._xtalk.T

    def capture(self, *, index: int) -> Frame:
        self.count += 1
        emitted = np.ascontiguousarray(self.projector.emitted, np.float32)
        digest = hashlib.sha1(emitted.tobytes()).hexdigest()
        irr = self._cache.get(digest)
        if irr is None:
            irr = self.irradiance(emitted, spp=self.spp, seed=index)
            self._cache = {digest: irr}  # consecutive repeats only (the black frames)
        raw = self._expose(jax.random.fold_in(self.key, index), irr)
        return sensor_frame(raw, self.config.sensor, frame_id=self.count, index=index, backend="mitsuba")

    def close(self) -> None:
        pass


def write_noiseless_frames(out: Path, camera: MitsubaCamera, plan: Sequence[Mapping[str, Any]]) -> None:
    """``gt/noiseless_frames.{npy,json}`` (module docstring): the expected capture of every PSP and
    dot frame of ``plan`` along the captures' (common) paths: read from the camera renderer's
    cache where the capture put it, else rendered. Kept when already written for the same frames."""
    gt = Path(out) / "gt"
    todo = [(i, r) for i, r in enumerate(plan) if r["sequence"] in ("psp", "dots")]
    files = [r["file"] for _, r in todo]
    listing = gt / "noiseless_frames.json"
    if listing.is_file() and json.loads(listing.read_text()).get("files") == files:
        return
    proj = VirtualProjector(camera.config)
    stack = np.zeros((len(todo),) + tuple(camera.config.camera_shape) + (3,), np.float32)
    for j, (i, r) in enumerate(todo):
        proj.show(np.ascontiguousarray(pattern_for_record(r, tuple(camera.config.projector_shape))))
        stack[j] = camera.irradiance(proj.emitted, spp=camera.spp, seed=i)
    tmp = gt / "noiseless_frames.partial.npy"
    np.save(tmp, stack)
    tmp.replace(gt / "noiseless_frames.npy")
    listing.write_text(json.dumps({"files": files}) + "\n")


def write_meshes(gt: Path, scene: MitsubaScene, view: str) -> list[Path]:
    (gt / "scene").mkdir(parents=True, exist_ok=True)
    paths = []
    for i, spec in enumerate(scene.objects):
        path = gt / "scene" / f"object{i}.ply"
        write_ply(path, *object_mesh(spec, VIEWS[view]))
        paths.append(path.resolve())
    return paths


def write_ground_truth(
    out: Path,
    camera: MitsubaCamera,
    config: SimConfig,
    pattern_images: Mapping[str, np.ndarray],
    info: dict[str, Any],
    *,
    hits: Mapping[str, np.ndarray],
    truth_spp: int,
    progress: bool = False,
) -> None:
    """``gt/`` (module docstring): the first hits (:meth:`MitsubaRenderer.first_hits`), then the
    expected images."""
    from tqdm import tqdm

    gt = out / "gt"
    (gt / "expected").mkdir(parents=True, exist_ok=True)
    images.write_image(gt / "correspondence.exr", hits["correspondence"], channel_names=("x_p", "y_p"))
    images.write_image(gt / "lit.png", (hits["lit"] * 255).astype(np.uint8))
    images.write_image(gt / "mask.png", (hits["mask"] * 255).astype(np.uint8))
    proj = VirtualProjector(config)
    shape = tuple(config.projector_shape) + (3,)
    radiance = camera.renderer.render(np.ones(shape, np.float32), spp=truth_spp, seed=2**30)
    xt = np.asarray(config.crosstalk, np.float32)
    flat = {n: np.broadcast_to(np.asarray(c, np.float32), shape) for n, c in patterns.CALIBRATION_COLORS.items()}
    flat["black"] = np.zeros(shape, np.float32)
    for n, pat in flat.items():
        proj.show(np.ascontiguousarray(pat))
        e = proj.emitted[0, 0]  # the flat frame's emitted colour (LUT, response and black level)
        images.write_image(gt / "expected" / f"{n}.exr", camera.gain * (radiance * e) @ xt.T)
    for i, (n, pat) in enumerate(tqdm(list(pattern_images.items()), desc="truth", disable=not progress)):
        proj.show(np.ascontiguousarray(pat))
        images.write_image(
            gt / "expected" / f"{n}.exr", camera.irradiance(proj.emitted, spp=truth_spp, seed=2**30 + 1 + i)
        )
    (gt / "gt.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")


def exposure_gain(renderer: MitsubaRenderer, config: SimConfig, mask_hint: np.ndarray, spp: int) -> float:
    """The camera gain that puts the white frame's 99th percentile on the lit scene at
    ``config.exposure_gain`` of the sensor's range (a lab sets its exposure the same way)."""
    shape = tuple(config.projector_shape) + (3,)
    rad = renderer.render(np.ones(shape, np.float32), spp=spp, seed=2**29)
    irr = rad @ np.asarray(config.crosstalk, np.float32).T
    vals = irr[mask_hint] if mask_hint.any() else irr.reshape(-1, 3)
    return float(config.exposure_gain / max(float(np.percentile(vals, 99)), 1e-12))


def simulate_mitsuba(
    out: str | Path,
    *,
    scene: str,
    view: str = "front",
    seed: int = 0,
    size: str = "default",
    cfa: str | None = "RGGB",
    dots: bool = True,
    dot_shifts: Sequence[Sequence[int]] | None = None,
    relight: Iterable[str] = ("red_white", "green_white", "gradient"),
    noise: bool = True,
    progress: bool = True,
    spp: int | None = None,
    truth_spp: int | None = None,
    paths: str | None = None,
    table: float | None = None,
    config: SimConfig | None = None,
    dot_spacing: int | None = None,
    projector_pixels: str = "bilinear",
    noiseless_frames: bool = False,
    render_cache: str | Path | None = None,
) -> Path:
    """Acquire a session of a Mitsuba ``scene`` (:data:`SCENES` or a JSON file) in ``view`` into
    ``out`` (resumable), with ``gt/`` (module docstring). Sizes are the virtual rig's
    (``hw.simulate.SIZES``: camera and projector shape, K, dot spacing). ``spp``, ``truth_spp``,
    ``paths`` and ``table`` override the scene's (:class:`MitsubaScene`). ``noiseless_frames`` (common paths
    only) also writes the expected PSP and dot frames, the oracle's input; ``render_cache`` (common
    paths only) keeps every render for any later session of the same view
    (:class:`MitsubaRenderer`; with ``noiseless_frames`` and no cache given, ``gt/renders``).
    ``projector_pixels``: what
    ``session.json`` declares (``"box"``: the pipeline samples box pixels, docs/design.md)."""
    from hw.simulate import relight_pattern_images, session_meta, sim_config

    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r} for a Mitsuba scene; choose one of {list(VIEWS)}")
    name, spec = scene_spec(scene, spp=spp, truth_spp=truth_spp, paths=paths, table=table)
    if noiseless_frames and spec.paths != "common":
        raise ValueError(
            "noiseless_frames: the expected PSP and dot frames are only known with paths='common'"
            f" (scene {name!r} has paths={spec.paths!r})"
        )
    cfg, spacing = sim_config(size, cfa=cfa)
    cfg = config or cfg
    spacing = dot_spacing or spacing
    out = Path(out)
    key = jax.random.fold_in(jax.random.key(seed), sum(map(ord, "mitsuba:" + name + "/" + view)))
    relight = list(relight)
    pattern_images = relight_pattern_images(relight, cfg.projector_shape)
    rig = {"backend": "mitsuba", "object": name, "view": view, "seed": seed, "size": size, "noise": noise,
           "sssjax": __import__("sssjax").__version__}  # fmt: skip
    gt = out / "gt"
    info_path = gt / "gt.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else None
    if info is not None:  # before anything is written: the meshes and frames there are that scene's
        # a session rendered before scenes had ``paths`` drew independent ones
        was = {"view": info.get("view"), "size": info.get("size"), "paths": "independent", **(info.get("scene") or {})}
        now = {"view": view, "size": size, **spec.to_dict()}
        diff = sorted(k for k in set(was) | set(now) if was.get(k) != now.get(k))
        if diff:
            raise ValueError(
                f"{info_path}: this session was rendered from another scene ({', '.join(diff)} differ);"
                " use another --out"
            )
    meta = session_meta(cfg, rig=rig)
    # The emitter's pixels are boxes; whether the session says so (and the pipeline samples box
    # pixels) is the caller's choice. Declared throughout, the raw U-Net gained 0.7-2.2 dB and the
    # refined one +0.03 dB on the validation view (docs/fidelity.md, "Physically based captures").
    if projector_pixels != "bilinear":
        meta["projector"]["pixels"] = projector_pixels
    if spec.table > 0:  # a lit table: the object mask needs the global light (docs/design.md, session.json)
        meta["mask"] = dict(LIT_TABLE_MASK, keep_components=len(spec.objects))
    writer = SessionWriter(out, meta)
    meshes = write_meshes(gt, spec, view)
    if noiseless_frames and render_cache is None:  # checked above: common paths
        render_cache = gt / "renders"  # the captures' renders, read again for the noiseless frames
    renderer = MitsubaRenderer(spec, meshes, cfg.camera_shape, cfg.projector_shape, cache=render_cache)
    if info is not None:
        gain = float(info["exposure_gain"])
    else:
        hits = renderer.first_hits()
        gain = exposure_gain(renderer, cfg, hits["lit"], spp=max(16, spec.spp))
    proj = VirtualProjector(cfg)
    camera = MitsubaCamera(renderer, proj, cfg, key=key, gain=gain, spp=spec.spp, noise=noise)
    if info is None:
        info = {
            "renderer": "mitsuba",
            "mitsuba_variant": renderer.mi.variant(),
            "object": name,
            "view": view,
            "seed": seed,
            "size": size,
            "k": cfg.k,
            "dot_spacing": spacing,
            "scene": spec.to_dict(),
            "exposure_gain": gain,
            "config": json.loads(json.dumps(dataclasses.asdict(cfg))),
            "expected_units": "camera irradiance (1 = full range), before noise and quantisation",
        }
        write_ground_truth(
            out, camera, cfg, pattern_images, info, hits=hits, truth_spp=spec.truth_spp, progress=progress
        )
    plan = plans.paper_plan(
        cfg.projector_shape, dot_spacing=spacing if dots else None, dot_shifts=dot_shifts, relight=relight
    )
    acquire(Rig(proj, camera), plan, writer, pattern_images=pattern_images, progress=progress)
    if noiseless_frames:
        write_noiseless_frames(out, camera, plan)
    return out
