"""The dataset of fractured objects: per-epoch sampling, random poses, batching.

Per sample and epoch (:meth:`AssemblyDataset.sample`): each part's canonical points ``y``
(``N`` area-weighted uniform surface samples; for point-cloud fragments a random subset of the
stored points) are centred on their mean ``c`` and rotated by a random ``Q`` (Haar on SO(3),
about z only, or none): ``x = (y - c) @ Q.T``. Ground truth is ``rot = Q.T``, ``trans = c``,
so ``y = x @ rot.T + trans`` (``rot @ x + trans`` per point). Parts are shuffled and padded to
``max_parts``. Everything is deterministic per ``(seed, epoch, index)``.

Batches (:meth:`AssemblyDataset.batches`) follow the contract of :mod:`jax_assembly.batch`.
Samples whose part count lies outside ``[min_parts, max_parts]`` are a filter, not an error:
they are counted in ``dataset.skipped.filtered`` and never raise.
"""
from __future__ import annotations

import collections
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..batch import BATCH_KEYS
from .errors import DataError, DataWarning, PartCountError
from .fragment_files import _Surface, _surface

__all__ = ["ROTATION_MODES", "quaternion_matrix", "random_rotations", "SampleRecord", "SkipSummary", "AssemblyDataset"]

ROTATION_MODES = ("so3", "z", "none")


def quaternion_matrix(q_x4: np.ndarray) -> np.ndarray:
    """Unit scalar-first quaternions ``(w, x, y, z)`` ``[..., 4]`` -> rotation matrices
    ``[..., 3, 3]`` (numpy; :func:`jax_assembly.geometry.quaternion_to_matrix` is the JAX one)."""
    w, x, y, z = np.moveaxis(np.asarray(q_x4), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def random_rotations(rng: np.random.Generator, n: int, mode: str = "so3") -> np.ndarray:
    """``n`` random rotations, float64 [n, 3, 3].

    ``so3``: Haar-uniform (normalised 4-D Gaussian quaternions); ``z``: uniform angle about
    the z axis; ``none``: identity.
    """
    if mode == "so3":
        q = rng.standard_normal((n, 4))
        return quaternion_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    if mode == "z":
        a = rng.uniform(0.0, 2.0 * np.pi, n)
        c, s, o, i = np.cos(a), np.sin(a), np.zeros(n), np.ones(n)
        return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1), np.stack([o, o, i], -1)], -2)
    if mode == "none":
        return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    raise ValueError(f"unknown rotation mode {mode!r}; choose from {', '.join(ROTATION_MODES)}")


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
      whole_object: every sample is its assembled object as one part (``P = 1``): the union
        of its pieces' surface samples, ``num_points // n`` per piece (the first
        ``num_points % n`` pieces one more), so the density matches the pieces posed
        together at ``num_points // n`` points each; ground truth is the whole object's pose.
        The part-count filter still counts the pieces. This trains the object-pose stage
        (``model.object_pose``, :mod:`jax_assembly.model.core`).
      skipped: a :class:`SkipSummary` already holding layout-level problems.
      name: used in messages.
    All meshes are read and validated here, once.
    """

    def __init__(self, records, *, num_points: int = 512, min_parts: int = 2, max_parts: int = 8,
                 rotation: str = "so3", seed: int = 0, limit: int | None = None, strict: bool = False,
                 check_manifold: bool = True, skipped: SkipSummary | None = None, name: str = "dataset",
                 whole_object: bool = False):
        if rotation not in ROTATION_MODES:
            raise ValueError(f"unknown rotation mode {rotation!r}; choose from {', '.join(ROTATION_MODES)}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if not 1 <= min_parts <= max_parts:
            raise ValueError(f"need 1 <= min_parts <= max_parts, got {min_parts}, {max_parts}")
        self.num_points, self.min_parts, self.max_parts = int(num_points), int(min_parts), int(max_parts)
        self.rotation, self.seed, self.strict, self.name = rotation, int(seed), strict, name
        self.whole_object = bool(whole_object)
        if self.whole_object and self.num_points < self.max_parts:
            raise ValueError(f"whole_object needs num_points >= max_parts (a point per piece), got "
                             f"{self.num_points} < {self.max_parts}")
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
        if self.whole_object:
            return self._sample_whole(index, epoch, with_canonical)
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

    def _sample_whole(self, index: int, epoch: int, with_canonical: bool) -> dict:
        """:meth:`sample` with ``whole_object``: one part, the union of the pieces."""
        rec, surfaces = self.records[index], self._surfaces[index]
        rng = np.random.default_rng([self.seed, epoch, index, 3])
        n, N = len(surfaces), self.num_points
        counts = np.full(n, N // n) + (np.arange(n) < N % n)
        y = np.concatenate([surfaces[i].sample(int(k), rng) for i, k in enumerate(counts)])
        Q = random_rotations(rng, 1, self.rotation)[0]
        c = y.mean(axis=0)
        out = {"points": ((y - c) @ Q.T).astype(np.float32)[None], "mask": np.ones(1, bool),
               "rot": Q.T.astype(np.float32)[None], "trans": c.astype(np.float32)[None], "num_parts": np.int32(1),
               "category": rec.category, "sample_id": rec.sample_id}
        if with_canonical:
            out["canonical"] = y.astype(np.float32)[None]
        return out

    def batch(self, indices, epoch: int = 0) -> dict:
        """Stack samples ``indices`` of ``epoch`` into the batch contract (see module doc)."""
        items = [self.sample(int(i), epoch) for i in indices]
        out = {k: np.stack([it[k] for it in items]) for k in BATCH_KEYS}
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
