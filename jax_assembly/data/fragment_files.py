"""Fragment files: reading and validating one part, surface sampling, and the mesh cache.

A fragment is a mesh (``.obj .ply .stl .off .glb``) or a point cloud (``.xyz .npy .csv``).
:func:`read_fragment` validates it; sampling draws ``N`` area-weighted uniform surface points
of a mesh (a random subset of a point cloud's points). Meshes are read once (in-memory cache
keyed by real path, modification time and size, so an edited file is re-read) and kept as
triangle arrays with an area CDF, so sampling a batch is pure numpy.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import MeshError
from .meshutil import read_obj

__all__ = ["MESH_SUFFIXES", "POINT_SUFFIXES", "FRAGMENT_SUFFIXES", "Fragment", "read_fragment", "sample_fragment"]

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb")
POINT_SUFFIXES = (".xyz", ".npy", ".csv")
FRAGMENT_SUFFIXES = MESH_SUFFIXES + POINT_SUFFIXES


@dataclass(frozen=True)
class Fragment:
    """One part read from disk.

    ``verts``: float64 [V, 3] (the points, for a point cloud); ``faces``: int64 [F, 3] or
    ``None`` for a point cloud.
    """

    path: str
    verts: np.ndarray
    faces: np.ndarray | None

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None


def _read_points_file(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        arr = np.load(path, allow_pickle=False)
    else:
        delim = "," if suffix == ".csv" else None
        arr = np.loadtxt(path, delimiter=delim, ndmin=2)
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"expected an [M, >=3] array of points, got shape {list(arr.shape)}")
    return arr[:, :3]


def _read_with_trimesh(path: Path):
    import trimesh

    loaded = trimesh.load(str(path), process=False)
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not geoms:
            points = [g for g in loaded.geometry.values() if isinstance(g, trimesh.PointCloud)]
            if points:
                return np.concatenate([np.asarray(p.vertices) for p in points]), None
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        loaded = trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, np.float64), None
    return np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)


def read_fragment(path, *, check_manifold: bool = True) -> Fragment:
    """Read and validate one fragment file: a mesh or a point cloud.

    Meshes: ``.obj .ply .stl .off .glb``; a ``.ply`` (or ``.obj``) with vertices but no faces
    is a point cloud. Point files: ``.npy`` ([M, >=3]), ``.xyz`` (whitespace-separated rows),
    ``.csv`` (comma-separated rows, e.g. NSM's ``partA-pc.csv``); extra columns (normals) are
    ignored.

    Raises :class:`MeshError` (``reason`` = ``unreadable``, ``empty``, ``nan``,
    ``zero_area`` or ``non_manifold``) with a message naming the file. ``check_manifold``
    rejects meshes with an edge shared by more than two triangles; open boundaries are fine
    for sampling and accepted.
    """
    path = Path(path)
    try:
        if path.suffix.lower() in POINT_SUFFIXES:
            verts, faces = _read_points_file(path), None
        elif path.suffix.lower() == ".obj":
            try:
                verts, faces = read_obj(path)
            except (ValueError, UnicodeDecodeError):
                verts, faces = _read_with_trimesh(path)
            if len(faces) == 0 and len(verts):
                faces = None
        elif path.suffix.lower() in MESH_SUFFIXES:
            verts, faces = _read_with_trimesh(path)
            if faces is not None and len(faces) == 0 and len(verts) and path.suffix.lower() == ".ply":
                faces = None
        else:
            raise ValueError(f"unsupported file type {path.suffix!r}")
    except Exception as exc:  # any parser failure: report it against the file
        raise MeshError(f"{path}: unreadable ({type(exc).__name__}: {exc})", path, "unreadable") from exc
    if len(verts) == 0 or (faces is not None and len(faces) == 0):
        raise MeshError(f"{path}: empty (no {'vertices' if len(verts) == 0 else 'faces'})", path, "empty")
    if not np.isfinite(verts).all():
        bad = int((~np.isfinite(verts)).any(axis=1).sum())
        raise MeshError(f"{path}: {bad} vertices have NaN/inf coordinates", path, "nan")
    if faces is None:
        return Fragment(str(path), verts, None)
    if faces.min() < 0 or faces.max() >= len(verts):
        raise MeshError(f"{path}: face indices out of range", path, "unreadable")
    area = _face_areas(verts, faces).sum()
    if not area > 1e-12:
        raise MeshError(f"{path}: zero surface area", path, "zero_area")
    if check_manifold:
        n_bad = _count_nonmanifold_edges(verts, faces)
        if n_bad:
            raise MeshError(f"{path}: {n_bad} non-manifold edges (shared by more than 2 triangles)",
                            path, "non_manifold")
    return Fragment(str(path), verts, faces)


def _face_areas(verts, faces) -> np.ndarray:
    a, b, c = (verts[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _count_nonmanifold_edges(verts, faces) -> int:
    """Edges shared by more than two triangles.

    Counted on the file's own vertex indices; a mesh with open edges by index (e.g. an STL
    triangle soup) is first welded at exactly coincident positions and counted again.
    """
    def over_used(f):
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).astype(np.int64)
        keys = np.sort(np.minimum(e[:, 0], e[:, 1]) * (int(f.max()) + 1) + np.maximum(e[:, 0], e[:, 1]))
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        counts = np.diff(np.r_[starts, len(keys)])
        return int((counts > 2).sum()), bool((counts == 1).any())

    n_bad, has_open = over_used(faces)
    if n_bad or not has_open:
        return n_bad
    _, canon = np.unique(verts, axis=0, return_inverse=True)
    return over_used(canon.reshape(-1)[faces])[0]


class _Surface:
    """Sampling data of one fragment: vertices, triangles and area CDF, or raw points.

    Kept compact (float64 vertices, int32 triangles, float32 CDF: ~28 bytes per triangle) so
    a whole benchmark's meshes fit in memory.
    """

    __slots__ = ("verts", "faces", "cdf", "points")

    def __init__(self, frag: Fragment):
        if frag.faces is None:
            self.points = frag.verts
            self.verts = self.faces = self.cdf = None
            return
        self.points = None
        self.verts = np.ascontiguousarray(frag.verts, np.float64)
        self.faces = np.ascontiguousarray(frag.faces, np.int32)
        cdf = np.cumsum(_face_areas(frag.verts, frag.faces))
        self.cdf = (cdf / cdf[-1]).astype(np.float32)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points, float64 [n, 3]: area-weighted uniform on the surface."""
        if self.points is not None:
            m = len(self.points)
            return self.points[rng.choice(m, n, replace=m < n)]
        r = rng.random(n, dtype=np.float32)
        tri = self.faces[np.minimum(np.searchsorted(self.cdf, r, side="right"), len(self.cdf) - 1)]
        a, b, c = self.verts[tri[:, 0]], self.verts[tri[:, 1]], self.verts[tri[:, 2]]
        u, v = rng.random((2, n))
        flip = u + v > 1.0  # fold the unit square onto the triangle
        u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
        return a + u[:, None] * (b - a) + v[:, None] * (c - a)


def sample_fragment(frag: Fragment, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points float64 [n, 3] of a fragment: area-weighted surface samples of a mesh,
    or a random subset (with replacement if it has fewer than ``n``) of a point cloud."""
    return _Surface(frag).sample(n, rng)


_SURFACE_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def _surface(path: str, check_manifold: bool) -> _Surface:
    """Cached :class:`_Surface` of a file; re-read when its mtime or size changes."""
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_mtime_ns, st.st_size, check_manifold)
    with _CACHE_LOCK:
        hit = _SURFACE_CACHE.get(key)
    if hit is None:
        hit = _Surface(read_fragment(path, check_manifold=check_manifold))
        with _CACHE_LOCK:
            _SURFACE_CACHE[key] = hit
    return hit
