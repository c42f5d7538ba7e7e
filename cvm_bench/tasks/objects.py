"""Procedural trimesh objects for the manipulation tasks: the target "pepper" and distractors.

Every object is generated deterministically from an integer ``variant`` (no downloads) and written
once to a cache directory as mesh files that SAPIEN loads: ``$CVM_BENCH_CACHE`` if set, else
``~/.cache/cvm_bench``, then ``objects/v2/<name>_<variant>/``. Writes are atomic (temp file + rename),
so several processes may fill the cache at once.

Object frame conventions (all lengths in metres):

- pepper: the body's spine is a parabola in the local xy plane, from the stem end (x = -L/2) to the
  tip (x = +L/2), bowed towards +y by ``sag``; the spine midpoint is the origin. Lying on its side,
  its lowest point is ``rest_z`` below the origin. Collision: ``len(collision_files)`` convex pieces.
- distractors: box, cylinder (upright), sphere, capsule (lying along x), random convex hull, each
  centred on its bounding box; one convex collision piece; ``rest_z`` = half height.

GPU-compatible collision: PhysX's GPU collision takes convex meshes of at most 64 vertices and 64 polygons
(``PxConvexMeshDesc``) and re-simplifies larger ones there, so the CPU and the GPU sim would collide different
shapes. A distractor's collision piece is therefore its mesh's hull, cut down where it is larger (spheres,
capsules: 75-137 vertices as PhysX cooked them) to ``GPU_HULL_POINTS`` (32) vertices by farthest-point sampling
from its lowest vertex (:func:`gpu_hull`): at most 60 triangles, so at most 60 polygons, and the resting height
is the mesh's own. The visual mesh stays the fine one. The pepper's six pieces cook to at most 64 vertices (20-58 over
the first 64 variants; the tests check every 16th of the 256); SAPIEN does not expose PhysX's polygon count.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from cvm_bench.io import atomic_write, atomic_write_text, cache_dir

CACHE_VERSION = "v2"  # v2: distractors have a GPU-compatible collision piece (collision.obj)
GPU_HULL_POINTS = 32  # at most 2 x 32 - 4 = 60 triangles: within PhysX GPU's 64 vertices and 64 polygons
DISTRACTOR_KINDS = ("box", "cylinder", "sphere", "capsule", "hull")
PEPPER_RGBA = (0.78, 0.06, 0.04, 1.0)
STEM_RGBA = (0.18, 0.45, 0.12, 1.0)
# Distractor colours: no reds/oranges, so the pepper stays visually distinct.
DISTRACTOR_PALETTE = (
    (0.12, 0.3, 0.85, 1.0),  # blue
    (0.95, 0.82, 0.15, 1.0),  # yellow
    (0.55, 0.25, 0.7, 1.0),  # purple
    (0.2, 0.75, 0.8, 1.0),  # cyan
    (0.82, 0.82, 0.8, 1.0),  # light grey
    (0.35, 0.35, 0.38, 1.0),  # dark grey
    (0.95, 0.55, 0.75, 1.0),  # pink
)
_SALT_PEPPER = 0x5E77E2
_SALT_DISTRACTOR = 0xD157AC


@dataclass(frozen=True)
class ObjectAsset:
    """Mesh files and metadata of one procedural object, ready for a SAPIEN actor builder.

    visual: (file, rgba) pairs; collision_files: convex pieces; rest_z: height of the frame origin
    above the table when the object rests in its canonical pose; radius_xy: footprint radius around
    the origin; meta: generation parameters (pepper: length, radius, sag, ...).
    """

    name: str
    kind: str
    variant: int
    visual: tuple[tuple[str, tuple[float, float, float, float]], ...]
    collision_files: tuple[str, ...]
    rest_z: float
    radius_xy: float
    meta: dict = field(default_factory=dict)


def _atomic_export(mesh: trimesh.Trimesh, path: Path) -> None:
    file_type = path.suffix.lstrip(".")
    atomic_write(path, lambda f: mesh.export(f, file_type=file_type))


def _atomic_json(obj: dict, path: Path) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True))


def _tube(spine: np.ndarray, radii: np.ndarray, n_around: int) -> trimesh.Trimesh:
    """Closed tube mesh around a planar (xy) polyline spine (K, 3) with per-ring radii (K,).

    End rings should have radius ~0; they are capped with a fan to the spine end points.
    """
    k = len(spine)
    tangent = np.gradient(spine, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(up, tangent)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(phi)[None, :, None] * up[None, None, :] + np.sin(phi)[None, :, None] * side[:, None, :]
    verts = spine[:, None, :] + radii[:, None, None] * ring  # (K, A, 3)
    verts = verts.reshape(-1, 3)
    faces = []
    for i in range(k - 1):
        for j in range(n_around):
            a, b = i * n_around + j, i * n_around + (j + 1) % n_around
            c, d = a + n_around, b + n_around
            faces += [[a, c, b], [b, c, d]]
    start, end = len(verts), len(verts) + 1
    verts = np.vstack([verts, spine[0], spine[-1]])
    last = (k - 1) * n_around
    for j in range(n_around):
        faces.append([start, j, (j + 1) % n_around])
        faces.append([end, last + (j + 1) % n_around, last + j])
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _pepper_geometry(variant: int) -> tuple[dict, trimesh.Trimesh, trimesh.Trimesh, list[trimesh.Trimesh]]:
    rng = np.random.default_rng([_SALT_PEPPER, variant])
    length = float(rng.uniform(0.12, 0.15))
    radius = float(rng.uniform(0.017, 0.021))
    sag = float(rng.uniform(0.008, 0.02))
    taper = float(rng.uniform(0.25, 0.45))  # tip radius shrinks by this fraction
    stem_len = float(rng.uniform(0.018, 0.028))
    stem_radius = float(rng.uniform(0.004, 0.006))
    t = np.linspace(-1.0, 1.0, 25)
    spine = np.stack([t * length / 2, sag * (1 - t**2) - sag * 2 / 3, np.zeros_like(t)], axis=1)
    # Rounded ends ((1 - t^4)^0.4), thick at the stem end, tapering towards the tip.
    radii = radius * (1 - t**4).clip(0) ** 0.4 * (1 - taper * (t + 1) / 2)
    radii[0] = radii[-1] = 1e-4
    body = _tube(spine, radii, 16)
    # Stem: a short, slightly bent tube sticking out of the thick end along -x.
    s = np.linspace(0.0, 1.0, 6)
    stem_spine = np.stack(
        [spine[0, 0] + 0.004 - s * stem_len, spine[0, 1] + 0.004 * s**2, np.zeros_like(s)], axis=1
    )
    stem_radii = np.full_like(s, stem_radius)
    stem_radii[0] = stem_radii[-1] = 1e-4
    stem = _tube(stem_spine, stem_radii, 8)
    # Convex collision pieces: 5 overlapping spine segments plus the stem.
    pieces = []
    ring_pts = body.vertices
    for lo, hi in [(0, 6), (5, 11), (10, 16), (15, 21), (20, 25)]:
        x_lo, x_hi = spine[lo, 0] - 1e-6, spine[hi - 1, 0] + 1e-6
        mask = (ring_pts[:, 0] >= x_lo) & (ring_pts[:, 0] <= x_hi)
        pieces.append(trimesh.convex.convex_hull(ring_pts[mask]))
    pieces.append(trimesh.convex.convex_hull(stem.vertices))
    meta = {
        "length": length,
        "radius": radius,
        "sag": sag,
        "taper": taper,
        "stem_length": stem_len,
        "spine_offset_y": -sag * 2 / 3,
    }
    return meta, body, stem, pieces


def pepper_asset(variant: int) -> ObjectAsset:
    """The target pepper number ``variant`` (int >= 0), generated on first use and cached."""
    variant = _check_variant(variant)
    d = cache_dir() / "objects" / CACHE_VERSION / f"pepper_{variant:05d}"
    meta_path = d / "meta.json"
    if not meta_path.exists():
        d.mkdir(parents=True, exist_ok=True)
        meta, body, stem, pieces = _pepper_geometry(variant)
        _atomic_export(body, d / "body.obj")
        _atomic_export(stem, d / "stem.obj")
        for i, p in enumerate(pieces):
            _atomic_export(p, d / f"hull_{i}.obj")
        verts = np.vstack([body.vertices, stem.vertices])
        meta["rest_z"] = float(-verts[:, 2].min())
        meta["radius_xy"] = float(np.linalg.norm(verts[:, :2], axis=1).max())
        meta["num_hulls"] = len(pieces)
        _atomic_json(meta, meta_path)  # written last: its presence means the directory is complete
    meta = json.loads(meta_path.read_text())
    return ObjectAsset(
        name=f"pepper_{variant}",
        kind="pepper",
        variant=variant,
        visual=((str(d / "body.obj"), PEPPER_RGBA), (str(d / "stem.obj"), STEM_RGBA)),
        collision_files=tuple(str(d / f"hull_{i}.obj") for i in range(meta["num_hulls"])),
        rest_z=meta["rest_z"],
        radius_xy=meta["radius_xy"],
        meta=meta,
    )


def _distractor_geometry(variant: int) -> tuple[str, trimesh.Trimesh, tuple]:
    rng = np.random.default_rng([_SALT_DISTRACTOR, variant])
    kind = DISTRACTOR_KINDS[int(rng.integers(len(DISTRACTOR_KINDS)))]
    color = DISTRACTOR_PALETTE[int(rng.integers(len(DISTRACTOR_PALETTE)))]
    if kind == "box":
        mesh = trimesh.creation.box(extents=rng.uniform([0.025, 0.025, 0.02], [0.05, 0.05, 0.05]))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(
            radius=rng.uniform(0.013, 0.024), height=rng.uniform(0.03, 0.06), sections=20
        )
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.015, 0.025))
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(
            height=rng.uniform(0.02, 0.04), radius=rng.uniform(0.012, 0.018), count=[12, 12]
        )
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    else:  # random convex hull of points in an ellipsoid
        axes = rng.uniform(0.015, 0.027, size=3)
        pts = rng.normal(size=(24, 3))
        pts = pts / np.linalg.norm(pts, axis=1, keepdims=True) * rng.uniform(0.6, 1.0, size=(24, 1)) * axes
        mesh = trimesh.convex.convex_hull(pts)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return kind, mesh, color


def _polygons(hull: trimesh.Trimesh) -> int:
    """The polygons of a convex hull: its coplanar faces merged (trimesh's facets), the rest one each."""
    merged = sum(len(f) for f in hull.facets)
    return len(hull.facets) + len(hull.faces) - merged


def gpu_hull(mesh: trimesh.Trimesh, max_points: int = GPU_HULL_POINTS) -> trimesh.Trimesh:
    """The convex hull of ``mesh``, GPU-compatible: the hull itself where it has at most 64 vertices and 64
    polygons (a box, a cylinder, a random hull), else the hull of ``max_points`` of its vertices chosen by
    farthest-point sampling from the lowest one (the first lowest by index: deterministic), so the piece rests
    at the mesh's height (a sphere, a capsule)."""
    hull = trimesh.convex.convex_hull(mesh.vertices)
    pts = np.asarray(hull.vertices, dtype=np.float64)
    if len(pts) <= 64 and _polygons(hull) <= 64:
        return hull
    chosen = [int(np.argmin(pts[:, 2]))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(max_points - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[nxt], axis=1))
    return trimesh.convex.convex_hull(pts[np.sort(chosen)])


def distractor_asset(variant: int) -> ObjectAsset:
    """Distractor number ``variant`` (int >= 0): its kind, size and colour follow from the variant."""
    variant = _check_variant(variant)
    d = cache_dir() / "objects" / CACHE_VERSION / f"distractor_{variant:05d}"
    meta_path = d / "meta.json"
    if not meta_path.exists():
        d.mkdir(parents=True, exist_ok=True)
        kind, mesh, color = _distractor_geometry(variant)
        _atomic_export(mesh, d / "mesh.obj")
        _atomic_export(gpu_hull(mesh), d / "collision.obj")
        meta = {
            "kind": kind,
            "rgba": list(color),
            "rest_z": float(-mesh.bounds[0, 2]),
            "radius_xy": float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max()),
            "extents": mesh.extents.tolist(),
        }
        _atomic_json(meta, meta_path)
    meta = json.loads(meta_path.read_text())
    mesh_file = str(d / "mesh.obj")
    return ObjectAsset(
        name=f"distractor_{variant}",
        kind=meta["kind"],
        variant=variant,
        visual=((mesh_file, tuple(meta["rgba"])),),
        collision_files=(str(d / "collision.obj"),),
        rest_z=meta["rest_z"],
        radius_xy=meta["radius_xy"],
        meta=meta,
    )


def _check_variant(variant) -> int:
    if isinstance(variant, bool) or not isinstance(variant, (int, np.integer)) or variant < 0:
        raise ValueError(f"object variant must be an int >= 0, got {variant!r}")
    return int(variant)
