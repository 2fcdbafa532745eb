"""Datasets of fractured objects: reading, validation, surface sampling, batching.

Three on-disk layouts are supported, each turned into an :class:`AssemblyDataset`:

* **Breaking Bad** (:func:`load_breaking_bad`): ``<root>/<subset>/<Category>/<shape_id>/
  {fractured,mode}_<k>/piece_<n>.<ext>`` with split files ``<root>/<subset>.<split>.txt`` (or
  ``<root>/data_split/<subset>.<split>.txt``) listing ``<subset>/<Category>/<shape_id>``
  lines. Every ``fractured_*`` / ``mode_*`` folder under a listed shape is one sample.
* **NSM** (:func:`load_nsm`): instance folders each holding part A and part B, either meshes
  (``partA.obj`` / ``partB.obj``; also ``.ply/.stl/.off/.glb``) or point files
  (``partA-pc.csv`` / ``partB-pc.csv`` as written by the NSM generator, or ``.npy`` /
  ``.xyz``); meshes are preferred when both exist. Instances come from a list file (one
  relative folder per line, first comma-separated field, like NSM's data csv) or, without one,
  from every folder under ``root`` that holds a part A file.
* **Plain folders** (:func:`load_fragment_folders`): every folder (``root`` included) that
  directly contains fragment files (meshes or point clouds) is one sample.

Per sample and epoch (:meth:`AssemblyDataset.sample`): each part's canonical points ``y``
(``N`` area-weighted uniform surface samples; for point-cloud fragments a random subset of the
stored points) are centred on their mean ``c`` and rotated by a random ``Q`` (Haar on SO(3),
about z only, or none): ``x = (y - c) @ Q.T``. Ground truth is ``rot = Q.T``, ``trans = c``,
so ``y = x @ rot.T + trans`` (``rot @ x + trans`` per point). Parts are shuffled and padded to
``max_parts``. Everything is deterministic per ``(seed, epoch, index)``.

Batches (:meth:`AssemblyDataset.batches`) follow the contract the training code relies on::

    points    float32 [B, P, N, 3]   (padded parts all zeros)
    mask      bool    [B, P]
    rot       float32 [B, P, 3, 3]   (identity for padded parts)
    trans     float32 [B, P, 3]      (zeros for padded parts)
    num_parts int32   [B]
    category  str     [B]
    sample_id str     [B]

Bad input (unreadable / empty / NaN / zero-area / non-manifold meshes, samples with fewer than
two parts, split-file lines that match no folder) is skipped with one :class:`DataWarning` and
counted in ``dataset.skipped``; ``strict=True`` raises the matching :class:`DataError`
subclass instead. Samples whose part count lies outside ``[min_parts, max_parts]`` are a
filter, not an error: they are counted in ``dataset.skipped.filtered`` and never raise.

Meshes are read once (in-memory cache keyed by real path, modification time and size, so an
edited file is re-read) and kept as triangle arrays with an area CDF; sampling a batch is pure
numpy.
"""
from __future__ import annotations

import collections
import difflib
import os
import re
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .meshutil import read_obj

__all__ = [
    "MESH_SUFFIXES",
    "POINT_SUFFIXES",
    "sample_fragment",
    "ROTATION_MODES",
    "DataError",
    "MeshError",
    "PartCountError",
    "SplitEntryError",
    "LayoutError",
    "DataWarning",
    "Fragment",
    "read_fragment",
    "SampleRecord",
    "SkipSummary",
    "AssemblyDataset",
    "load_breaking_bad",
    "load_nsm",
    "load_fragment_folders",
    "open_dataset",
    "random_rotations",
]

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb")
POINT_SUFFIXES = (".xyz", ".npy", ".csv")
ROTATION_MODES = ("so3", "z", "none")


# ----------------------------------------------------------------------------- errors
class DataError(Exception):
    """Base class of data problems; ``path`` names the offending file or folder."""

    reason = "data_error"

    def __init__(self, message: str, path=None):
        super().__init__(message)
        self.path = None if path is None else str(path)


class MeshError(DataError):
    """A fragment file is unreadable, empty, has NaN/inf coordinates, zero area or
    non-manifold edges. ``reason`` is one of those words."""

    def __init__(self, message: str, path=None, reason: str = "mesh"):
        super().__init__(message, path)
        self.reason = reason


class PartCountError(DataError):
    """A sample folder holds fewer than two parts (or misses an NSM part)."""

    reason = "part_count"


class SplitEntryError(DataError):
    """A split-file line matches no folder, or a folder without samples."""

    reason = "split_entry"


class LayoutError(DataError):
    """The dataset root itself is unusable (no split file, no samples); always raised."""

    reason = "layout"


class DataWarning(UserWarning):
    """Emitted once per dataset when samples were skipped."""


# ----------------------------------------------------------------------------- fragments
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


def _natural_key(path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", Path(path).name)]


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


# ----------------------------------------------------------------------------- surfaces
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


def random_rotations(rng: np.random.Generator, n: int, mode: str = "so3") -> np.ndarray:
    """``n`` random rotations, float64 [n, 3, 3].

    ``so3``: Haar-uniform (normalised 4-D Gaussian quaternions); ``z``: uniform angle about
    the z axis; ``none``: identity.
    """
    if mode == "so3":
        q = rng.standard_normal((n, 4))
        w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
        return np.stack([
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ], -2)
    if mode == "z":
        a = rng.uniform(0.0, 2.0 * np.pi, n)
        c, s, o, i = np.cos(a), np.sin(a), np.zeros(n), np.ones(n)
        return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1), np.stack([o, o, i], -1)], -2)
    if mode == "none":
        return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    raise ValueError(f"unknown rotation mode {mode!r}; choose from {', '.join(ROTATION_MODES)}")


# ----------------------------------------------------------------------------- records
@dataclass(frozen=True)
class SampleRecord:
    """One sample on disk: id (e.g. ``everyday/Bowl/bowl_0003/fractured_2``), category,
    its part files, the group it belongs to (the shape, for ``limit``) and its folder."""

    sample_id: str
    category: str
    part_paths: tuple
    group: str
    folder: str


class SkipSummary:
    """Skipped samples by reason (``counts``), with ``entries`` ``[(reason, path, message)]``,
    plus ``filtered``: samples left out by the part-count filter (not errors)."""

    def __init__(self):
        self.counts: collections.Counter = collections.Counter()
        self.filtered: collections.Counter = collections.Counter()
        self.entries: list = []

    def add(self, err: DataError) -> None:
        self.counts[err.reason] += 1
        self.entries.append((err.reason, err.path, str(err)))

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def __len__(self) -> int:
        return self.total

    def __str__(self) -> str:
        parts = [f"{self.total} skipped"]
        if self.counts:
            parts.append("(" + ", ".join(f"{k}: {v}" for k, v in sorted(self.counts.items())) + ")")
        if self.filtered:
            parts.append("; filtered " + ", ".join(f"{k}: {v}" for k, v in sorted(self.filtered.items())))
        return " ".join(parts)


def _limit_groups(records, limit):
    """Keep the records of the first ``limit`` groups in a fixed, category-balanced order.

    Groups are shuffled per category with a fixed seed and interleaved round-robin over the
    categories, so ``limit=a`` selects a subset of ``limit=b`` for ``a < b``.
    """
    if limit is None:
        return records
    by_cat: dict = {}
    for r in records:
        by_cat.setdefault(r.category, {}).setdefault(r.group, None)
    queues = []
    for cat in sorted(by_cat):
        groups = sorted(by_cat[cat])
        order = np.random.default_rng([20230, len(groups)]).permutation(len(groups))
        queues.append([groups[i] for i in order])
    chosen, depth = [], 0
    while len(chosen) < limit and any(depth < len(q) for q in queues):
        chosen.extend(q[depth] for q in queues if depth < len(q))
        depth += 1
    keep = set(chosen[:limit])
    return [r for r in records if r.group in keep]


# ----------------------------------------------------------------------------- dataset
class AssemblyDataset:
    """Fractured-object samples with per-epoch random surface sampling and poses.

    Args:
      records: :class:`SampleRecord` list (from one of the ``load_*`` functions).
      num_points: points per part ``N``.
      min_parts, max_parts: keep samples with this many parts; ``P = max_parts`` slots.
      rotation: ``'so3'`` (default), ``'z'`` (vertical axis only) or ``'none'``.
      seed: base seed; sample ``i`` of epoch ``e`` uses ``(seed, e, i)``.
      limit: keep only the first ``limit`` shapes (groups) in a fixed category-balanced order.
      strict: raise :class:`DataError` subclasses instead of skipping bad samples.
      check_manifold: reject meshes with non-manifold edges.
      skipped: a :class:`SkipSummary` already holding layout-level problems.
      name: used in messages.
    All meshes are read and validated here, once.
    """

    def __init__(self, records, *, num_points: int = 512, min_parts: int = 2, max_parts: int = 8,
                 rotation: str = "so3", seed: int = 0, limit: int | None = None, strict: bool = False,
                 check_manifold: bool = True, skipped: SkipSummary | None = None, name: str = "dataset"):
        if rotation not in ROTATION_MODES:
            raise ValueError(f"unknown rotation mode {rotation!r}; choose from {', '.join(ROTATION_MODES)}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if not 1 <= min_parts <= max_parts:
            raise ValueError(f"need 1 <= min_parts <= max_parts, got {min_parts}, {max_parts}")
        self.num_points, self.min_parts, self.max_parts = int(num_points), int(min_parts), int(max_parts)
        self.rotation, self.seed, self.strict, self.name = rotation, int(seed), strict, name
        self.skipped = skipped if skipped is not None else SkipSummary()
        self.records: list[SampleRecord] = []
        self._surfaces: list[list[_Surface]] = []
        for rec in _limit_groups(list(records), limit):
            n = len(rec.part_paths)
            if n < 2:
                self._fail(PartCountError(
                    f"{rec.folder}: {n} part file(s); a sample needs at least 2", rec.folder))
                continue
            if not self.min_parts <= n <= self.max_parts:
                self.skipped.filtered["part_count"] += 1
                continue
            try:
                surfaces = [_surface(p, check_manifold) for p in rec.part_paths]
            except DataError as err:
                self._fail(err)
                continue
            self.records.append(rec)
            self._surfaces.append(surfaces)
        if self.skipped.total:
            first = "; ".join(m for _, _, m in self.skipped.entries[:3])
            warnings.warn(DataWarning(f"{name}: {self.skipped} - first: {first} (see dataset.skipped)"),
                          stacklevel=3)

    def _fail(self, err: DataError) -> None:
        if self.strict:
            raise err
        self.skipped.add(err)

    def __len__(self) -> int:
        return len(self.records)

    @property
    def categories(self) -> list[str]:
        """Sorted category names present."""
        return sorted({r.category for r in self.records})

    def sample(self, index: int, epoch: int = 0, with_canonical: bool = False) -> dict:
        """One sample as numpy arrays (the batch contract without the batch axis).

        With ``with_canonical`` also ``canonical``: float32 [P, N, 3], the sampled points in
        the assembled frame (``points @ rot.T + trans`` for real parts).
        """
        rec, surfaces = self.records[index], self._surfaces[index]
        rng = np.random.default_rng([self.seed, epoch, index, 1])
        P, N, n = self.max_parts, self.num_points, len(surfaces)
        order = rng.permutation(n)
        Q = random_rotations(rng, n, self.rotation)
        points = np.zeros((P, N, 3), np.float32)
        canonical = np.zeros((P, N, 3), np.float32)
        rot = np.broadcast_to(np.eye(3, dtype=np.float32), (P, 3, 3)).copy()
        trans = np.zeros((P, 3), np.float32)
        for slot, part in enumerate(order):
            y = surfaces[part].sample(N, rng)
            c = y.mean(axis=0)
            points[slot] = (y - c) @ Q[slot].T
            rot[slot], trans[slot], canonical[slot] = Q[slot].T, c, y
        mask = np.zeros(P, bool)
        mask[:n] = True
        out = {"points": points, "mask": mask, "rot": rot, "trans": trans, "num_parts": np.int32(n),
               "category": rec.category, "sample_id": rec.sample_id}
        if with_canonical:
            out["canonical"] = canonical
        return out

    def batch(self, indices, epoch: int = 0) -> dict:
        """Stack samples ``indices`` of ``epoch`` into the batch contract (see module doc)."""
        items = [self.sample(int(i), epoch) for i in indices]
        out = {k: np.stack([it[k] for it in items]) for k in ("points", "mask", "rot", "trans")}
        out["num_parts"] = np.array([it["num_parts"] for it in items], np.int32)
        out["category"] = np.array([it["category"] for it in items], dtype=str)
        out["sample_id"] = np.array([it["sample_id"] for it in items], dtype=str)
        return out

    def epoch_order(self, epoch: int, shuffle: bool = True) -> np.ndarray:
        """Sample order of an epoch (a seeded permutation, or ``arange`` without shuffling)."""
        if not shuffle:
            return np.arange(len(self))
        return np.random.default_rng([self.seed, epoch, 0, 2]).permutation(len(self))

    def num_batches(self, batch_size: int, drop_last: bool = False) -> int:
        return len(self) // batch_size if drop_last else -(-len(self) // batch_size)

    def batches(self, batch_size: int, epoch: int = 0, *, shuffle: bool = True, drop_last: bool = False,
                prefetch: int = 2, threads: int = 1, start: int = 0):
        """Iterate over the batches of one epoch, from batch index ``start`` on (to resume
        mid-epoch without sampling the skipped batches).

        ``prefetch`` batches are prepared ahead by ``threads`` background threads (0: build
        them in the caller's thread). Batches come out in order; the result is identical for
        any ``prefetch`` / ``threads``. Closing the iterator early cancels pending work.
        """
        order = self.epoch_order(epoch, shuffle)
        chunks = [order[i:i + batch_size] for i in range(0, len(order), batch_size)]
        if drop_last and chunks and len(chunks[-1]) < batch_size:
            chunks.pop()
        chunks = chunks[start:]
        if prefetch <= 0:
            for idx in chunks:
                yield self.batch(idx, epoch)
            return
        pool = ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="batch-prefetch")
        pending = collections.deque()
        try:
            it = iter(chunks)
            for idx in it:
                pending.append(pool.submit(self.batch, idx, epoch))
                if len(pending) >= prefetch:
                    break
            while pending:
                ready = pending.popleft()
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(pool.submit(self.batch, nxt, epoch))
                yield ready.result()
        finally:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=False)


# ----------------------------------------------------------------------------- layouts
def _fragment_files(folder: Path, suffixes=MESH_SUFFIXES + POINT_SUFFIXES) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes
             and not p.name.startswith(".")]
    return sorted(files, key=_natural_key)


def _find_split_file(root: Path, subset: str, split: str) -> Path:
    for cand in (root / f"{subset}.{split}.txt", root / "data_split" / f"{subset}.{split}.txt"):
        if cand.is_file():
            return cand
    raise LayoutError(
        f"no split file {subset}.{split}.txt in {root} or {root / 'data_split'}", root / f"{subset}.{split}.txt")


def load_breaking_bad(root, subset: str = "everyday", split: str = "train", **dataset_kwargs) -> AssemblyDataset:
    """Dataset of a Breaking Bad layout split (see the module doc).

    ``dataset_kwargs`` go to :class:`AssemblyDataset` (``num_points``, ``min_parts``,
    ``max_parts``, ``rotation``, ``seed``, ``limit``, ``strict``, ...). A split line that
    matches no folder is reported with the closest existing ``<subset>/<Category>/<shape_id>``
    names; a line without the ``<subset>/`` prefix is also looked up under ``<root>/<subset>``.
    """
    root = Path(root)
    split_file = _find_split_file(root, subset, split)
    strict = dataset_kwargs.get("strict", False)
    skipped = SkipSummary()
    existing = None
    records = []
    for lineno, raw in enumerate(split_file.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip().strip("/")
        if not line or line.startswith("#"):
            continue
        shape_dir = root / line
        if not shape_dir.is_dir() and not line.startswith(subset + "/"):
            shape_dir = root / subset / line
        if not shape_dir.is_dir():
            if existing is None:
                existing = sorted(str(p.relative_to(root)) for p in root.glob(f"{subset}/*/*") if p.is_dir())
            close = difflib.get_close_matches(line, existing, n=3, cutoff=0.5)
            folded = [e for e in existing if e.lower() == line.lower()]
            hint = (f"closest existing: {', '.join(folded or close)}" if (folded or close)
                    else f"{len(existing)} shape folders exist under {root / subset}")
            err = SplitEntryError(f"{split_file}:{lineno}: '{line}' matches no folder under {root}; {hint}",
                                  split_file)
            if strict:
                raise err
            skipped.add(err)
            continue
        samples = sorted((p for p in shape_dir.iterdir() if p.is_dir() and re.fullmatch(r"(fractured|mode)_\d+", p.name)),
                         key=_natural_key)
        if not samples:
            err = SplitEntryError(f"{split_file}:{lineno}: {shape_dir} has no fractured_*/mode_* folders", shape_dir)
            if strict:
                raise err
            skipped.add(err)
            continue
        rel_shape = str(shape_dir.relative_to(root))
        category = shape_dir.parent.name
        for sdir in samples:
            records.append(SampleRecord(f"{rel_shape}/{sdir.name}", category,
                                        tuple(str(p) for p in _fragment_files(sdir, MESH_SUFFIXES)),
                                        rel_shape, str(sdir)))
    if not records and not skipped.total:
        raise LayoutError(f"{split_file} lists no samples", split_file)
    return AssemblyDataset(records, skipped=skipped, name=f"{root}/{subset}.{split}", **dataset_kwargs)


_NSM_MESH = tuple(f"part{{}}{s}" for s in MESH_SUFFIXES)
_NSM_POINTS = ("part{}-pc.csv", "part{}-pc.npy", "part{}.npy", "part{}-pc.xyz", "part{}.xyz", "part{}-pc.ply")


def _nsm_part(folder: Path, which: str):
    for pattern in _NSM_MESH + _NSM_POINTS:
        cand = folder / pattern.format(which)
        if cand.is_file():
            return cand
    return None


def load_nsm(root, list_file=None, **dataset_kwargs) -> AssemblyDataset:
    """Dataset of an NSM-style two-part layout (see the module doc).

    ``list_file``: optional text/csv file, one instance folder (relative to ``root``) per line
    in its first comma-separated field. The category is the first path component of the
    instance folder (relative to ``root``); ``limit`` counts instances.
    """
    root = Path(root)
    strict = dataset_kwargs.get("strict", False)
    skipped = SkipSummary()
    if list_file is not None:
        rels = []
        for raw in Path(list_file).read_text(encoding="utf-8").splitlines():
            field = raw.split(",")[0].strip().strip("/")
            if field and not field.startswith("#"):
                rels.append(field)
    else:
        found = {p.parent for pat in _NSM_MESH + _NSM_POINTS for p in root.rglob(pat.format("A"))}
        rels = sorted(str(d.relative_to(root)) for d in found)
    if not rels:
        raise LayoutError(f"no NSM instances (folders with partA/partB files) under {root}", root)
    records = []
    for rel in rels:
        folder = root / rel
        parts = [_nsm_part(folder, w) for w in "AB"]
        missing = [w for w, p in zip("AB", parts) if p is None]
        if missing:
            err = PartCountError(f"{folder}: missing part {' and '.join(missing)} "
                                 f"(expected partA/partB mesh or -pc.csv/.npy files)", folder)
            if strict:
                raise err
            skipped.add(err)
            continue
        category = Path(rel).parts[0] if rel not in ("", ".") else root.name
        records.append(SampleRecord(f"nsm/{rel}", category, tuple(str(p) for p in parts), rel, str(folder)))
    kwargs = {"min_parts": 2, "max_parts": 2, **dataset_kwargs}
    return AssemblyDataset(records, skipped=skipped, name=f"{root} (NSM)", **kwargs)


def load_fragment_folders(root, **dataset_kwargs) -> AssemblyDataset:
    """Dataset where every folder under ``root`` (``root`` included) that directly holds
    fragment files (meshes or point clouds) is one sample. The category is the first path
    component below ``root`` (``root``'s own name for files directly in it)."""
    root = Path(root)
    folders = [root] + sorted((p for p in root.rglob("*") if p.is_dir()), key=lambda p: str(p))
    records = []
    for folder in folders:
        files = _fragment_files(folder)
        if not files:
            continue
        rel = folder.relative_to(root)
        rel_s = str(rel) if str(rel) != "." else root.name
        category = rel.parts[0] if rel.parts else root.name
        records.append(SampleRecord(rel_s, category, tuple(str(p) for p in files), rel_s, str(folder)))
    if not records:
        raise LayoutError(f"no fragment files ({', '.join(MESH_SUFFIXES + POINT_SUFFIXES)}) under {root}", root)
    return AssemblyDataset(records, name=str(root), **dataset_kwargs)


def open_dataset(root, subset: str | None = None, split: str = "train", layout: str = "auto",
                 **dataset_kwargs) -> AssemblyDataset:
    """Open ``root`` in the given ``layout`` (``breaking_bad``, ``nsm``, ``folder`` or
    ``auto``: Breaking Bad if a ``<subset>.<split>.txt`` split file exists, else NSM if any
    ``partA`` file exists, else plain folders). Without ``subset``, the only subset with a
    ``<subset>.<split>.txt`` file is used (:class:`LayoutError` if there are several)."""
    root = Path(root)
    if layout == "auto":
        if subset is None:
            names = sorted(p.name[: -len(f".{split}.txt")] for p in root.glob(f"*.{split}.txt"))
            names += sorted(p.name[: -len(f".{split}.txt")] for p in root.glob(f"data_split/*.{split}.txt"))
            if len(names) > 1:
                raise LayoutError(f"{root} holds several subsets ({', '.join(names)}); pass subset=", root)
            subset = names[0] if names else None
        if subset is not None and any(c.is_file() for c in (root / f"{subset}.{split}.txt",
                                                           root / "data_split" / f"{subset}.{split}.txt")):
            layout = "breaking_bad"
        elif any(_nsm_part(p.parent, "A") for p in root.rglob("partA*")):
            layout = "nsm"
        else:
            layout = "folder"
    if layout == "breaking_bad":
        return load_breaking_bad(root, subset or "everyday", split, **dataset_kwargs)
    if layout == "nsm":
        return load_nsm(root, **dataset_kwargs)
    if layout == "folder":
        return load_fragment_folders(root, **dataset_kwargs)
    raise ValueError(f"unknown layout {layout!r}; choose from auto, breaking_bad, nsm, folder")
