"""Multi-part fractures: a sequential, optionally noisy, Voronoi partition of a solid.

Seeds ``s_0 .. s_{K-1}`` are drawn uniformly inside the object. Pieces are carved one after
another from what is left of the object::

    remaining = object
    piece_k   = remaining ∩ H(k, k+1) ∩ ... ∩ H(k, K-1)      (k < K-1)
    remaining = remaining − piece_k
    piece_{K-1} = remaining

where ``H(k, j)`` is the half-space of points closer to ``s_k`` than to ``s_j``. With planar
walls this is exactly the Voronoi diagram of the seeds restricted to the object. With
``wall_noise > 0`` every ``H(k, j)`` is bounded by a smooth random heightfield over the
bisector plane instead, so fracture surfaces are curved. Either way the pieces are an exact
partition of the object (up to boolean precision): each point belongs to the first piece
whose region contains it, and the last piece takes the rest.

Pieces are then split into connected components (crumbs below :data:`CRUMB_FRACTION` of the
volume, which booleans can leave on seams, are dropped). While a component is smaller than
``min_volume_fraction`` of the object, or there are more than ``max_parts``, the smallest one
is merged into the neighbour it shares the largest contact area with: the seeds of the two
pieces form one group and the object is partitioned again, each group's region being the
union of its seeds' cells against the later groups' seeds. The result is rejected
(``None``) if fewer than ``min_parts`` pieces remain.
"""
from __future__ import annotations

import manifold3d as mf
import numpy as np
import trimesh

from .cuts import slab_arrays
from .meshutil import components, from_arrays, to_arrays, written_mesh_problem

__all__ = ["CRUMB_FRACTION", "FractureError", "interior_points", "noisy_halfspace", "voronoi_pieces", "next_merge", "fracture"]

_NOISE_GRID_MAX = 64
ROUGH_WAVES = 6
"""Waves of the fine octave of a rough wall (``roughness > 0``)."""
ROUGH_RATIO = 4.0
"""A rough wall's fine octave has about ``wavelength / ROUGH_RATIO``."""
CRUMB_FRACTION = 1e-6
"""Fragments below this volume fraction (boolean debris on seams) are dropped."""


class FractureError(RuntimeError):
    """A fracture attempt produced pieces that cannot be made valid (the caller retries)."""

_NOISE_WAVES = 4


def interior_points(solid: mf.Manifold, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` points uniform in the solid's volume (rejection sampling): float64 [count, 3]."""
    verts, faces = to_arrays(solid)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    lo, hi = verts.min(0), verts.max(0)
    frac = max(solid.volume() / float(np.prod(hi - lo)), 1e-3)
    found = []
    for _ in range(50):
        cand = rng.uniform(lo, hi, (int(4 * count / frac) + 16, 3))
        found.extend(cand[mesh.contains(cand)])
        if len(found) >= count:
            return np.asarray(found[:count])
    raise RuntimeError("could not sample interior points (is the solid closed?)")


def _frame(normal_3):
    """Right-handed orthonormal ``(u, v, w)`` with ``w = normal`` (rows of a 3x3)."""
    w = normal_3 / np.linalg.norm(normal_3)
    helper = np.eye(3)[np.argmin(np.abs(w))]
    u = np.cross(helper, w)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(w, u), w])


def noisy_halfspace(point_3, normal_3, cover_Mx3, amplitude: float, wavelength: float,
                    rng: np.random.Generator, roughness: float = 0.0) -> mf.Manifold:
    """Solid ``{x : (x - p).n >= -h(u, v)}`` for a smooth random ``h`` with
    ``|h| <= amplitude + roughness``.

    ``h`` is a sum of a few random plane waves of about ``wavelength``; ``(u, v)`` are
    coordinates in the plane through ``point`` with normal ``normal``. With ``roughness > 0``
    a second octave of :data:`ROUGH_WAVES` waves of about ``wavelength / ROUGH_RATIO`` and
    amplitude ``roughness`` is added (drawn after the first, on a grid as fine as the cap allows): a rough wall.
    The solid is bounded: a heightfield prism over a square window that covers the points
    ``cover`` (projected onto the plane, plus a margin) and reaches deeper than all of them.
    """
    frame = _frame(-np.asarray(normal_3, np.float64))  # local z' along -normal
    local = (np.asarray(cover_Mx3, np.float64) - point_3) @ frame.T
    margin = 2.0 * (amplitude + roughness) + 0.05
    centre = 0.5 * (local[:, :2].min(0) + local[:, :2].max(0))
    half = 0.5 * float((local[:, :2].max(0) - local[:, :2].min(0)).max()) + margin
    if roughness > 0:
        # the same cap as a smooth wall's grid (a fine octave is then about 3 grid steps long on a
        # unit object: rough, and half the cost of a 96-step grid)
        n_grid = int(np.clip(np.ceil(2 * half / (wavelength / ROUGH_RATIO / 6)), 8, _NOISE_GRID_MAX))
    else:
        n_grid = int(np.clip(np.ceil(2 * half / (wavelength / 8)), 8, _NOISE_GRID_MAX))
    lin = np.linspace(-half, half, n_grid)
    uu, vv = np.meshgrid(lin + centre[0], lin + centre[1], indexing="ij")
    h = np.zeros_like(uu)
    for _ in range(_NOISE_WAVES):
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / (wavelength * rng.uniform(0.7, 1.4))
        h += np.sin(k * (np.cos(ang) * uu + np.sin(ang) * vv) + rng.uniform(0, 2 * np.pi))
    h *= amplitude / _NOISE_WAVES
    if roughness > 0:
        fine = np.zeros_like(uu)
        for _ in range(ROUGH_WAVES):
            ang = rng.uniform(0, 2 * np.pi)
            k = 2 * np.pi * ROUGH_RATIO / (wavelength * rng.uniform(0.7, 1.4))
            fine += np.sin(k * (np.cos(ang) * uu + np.sin(ang) * vv) + rng.uniform(0, 2 * np.pi))
        h += fine * (roughness / ROUGH_WAVES)
    depth = float(max(0.0, -local[:, 2].min())) + margin
    verts, faces = slab_arrays(h, lin, depth)
    verts[:, :2] += centre
    return from_arrays(verts @ frame + np.asarray(point_3, np.float64), faces)


def _cell(seeds_Kx3, k: int, others, box: mf.Manifold, wall_noise: float, wavelength: float,
          wall_entropy: int, walls_cache: dict, roughness: float = 0.0) -> mf.Manifold:
    """Points of ``box`` closer to seed ``k`` than to every seed in ``others`` (noisy walls
    where ``wall_noise > 0``; the wall on ``k``'s side of ``(k, j)`` is drawn from its own
    stream over the whole box and kept in ``walls_cache``, so a re-partition with other
    groups reuses it)."""
    if not others:
        return box
    normals = seeds_Kx3[k] - seeds_Kx3[others]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    mids = 0.5 * (seeds_Kx3[k] + seeds_Kx3[others])
    region = box
    for n, mid in zip(normals, mids):
        region = region.trim_by_plane(tuple(n), float(mid @ n))
    if wall_noise + roughness > 0 and not region.is_empty():
        # replace each wall the planar cell actually touches by a noisy one; walls
        # farther than twice the amplitude from the cell cannot reach it
        corners = to_arrays(region)[0]
        gaps = np.einsum("vi,ji->vj", corners, normals) - np.einsum("ji,ji->j", mids, normals)
        box_corners = to_arrays(box)[0]
        walls = []
        for j, n, mid, gap in zip(others, normals, mids, gaps.min(0)):
            if gap > 2.0 * (wall_noise + roughness):
                continue
            if (k, j) not in walls_cache:
                walls_cache[(k, j)] = noisy_halfspace(mid, n, box_corners, wall_noise, wavelength,
                                                      np.random.default_rng([wall_entropy, k, j]), roughness)
            walls.append(walls_cache[(k, j)])
        region = mf.Manifold.batch_boolean([box] + walls, mf.OpType.Intersect)
    return region


def voronoi_pieces(solid: mf.Manifold, seeds_Kx3, rng: np.random.Generator,
                   wall_noise: float = 0.0, wavelength: float = 0.35, groups=None,
                   walls_cache: dict | None = None, roughness: float = 0.0) -> list[mf.Manifold]:
    """Sequential (noisy) Voronoi partition of ``solid`` by ``seeds``; see the module doc.

    ``groups`` (default: one group per seed) lists seed indices whose cells form one piece;
    the cells of a group are computed against the seeds of later groups only, so they
    overlap and their union is robust (no boolean between faces that merely touch).
    ``rng`` is drawn from once (the walls' entropy). Returns one solid per group (some
    possibly empty or disconnected); their union is ``solid``. ``walls_cache`` (a dict kept
    by the caller between calls with the same seeds and ``rng`` state) saves redrawing walls.
    """
    seeds = np.asarray(seeds_Kx3, np.float64)
    groups = [[k] for k in range(len(seeds))] if groups is None else [list(g) for g in groups]
    wall_entropy = int(rng.integers(2**63))
    walls_cache = {} if walls_cache is None else walls_cache
    lo, hi = np.asarray(solid.bounding_box()).reshape(2, 3)
    box = mf.Manifold.cube(tuple(hi - lo + 0.1)).translate(tuple(lo - 0.05))
    remaining, pieces = solid, []
    for g, group in enumerate(groups[:-1]):
        later = [j for other in groups[g + 1:] for j in other]
        cells = [_cell(seeds, k, later, box, wall_noise, wavelength, wall_entropy, walls_cache, roughness)
                 for k in group]
        region = cells[0] if len(cells) == 1 else mf.Manifold.batch_boolean(cells, mf.OpType.Add)
        # one split against the region gives both the piece and the rest, so the two share
        # the region's walls exactly and no face of the object is ever subtracted from itself
        piece, remaining = remaining.split(region)
        pieces.append(piece)
    pieces.append(remaining)
    return pieces


def _boxes_touch(a: mf.Manifold, b: mf.Manifold, tol: float) -> bool:
    lo_a, hi_a = np.asarray(a.bounding_box()).reshape(2, 3)
    lo_b, hi_b = np.asarray(b.bounding_box()).reshape(2, 3)
    return bool(np.all(lo_a <= hi_b + tol) and np.all(lo_b <= hi_a + tol))


def next_merge(fragments: list[mf.Manifold], total_volume: float, min_volume_fraction: float,
               max_parts: int):
    """Which fragment should merge into which next: ``(small, neighbour)`` indices, or ``None``.

    While some fragment holds less than ``min_volume_fraction * total_volume`` or there are
    more than ``max_parts`` fragments, the smallest fragment merges into the fragment that
    shares the largest contact area with it (contact = half the surface area that disappears
    in their union). A fragment that touches no other is a :class:`FractureError`.
    """
    if len(fragments) <= 1:
        return None
    vols = np.array([f.volume() for f in fragments])
    i = int(np.argmin(vols))
    if vols[i] >= min_volume_fraction * total_volume and len(fragments) <= max_parts:
        return None
    small, tol = fragments[i], 1e-6 * total_volume ** (1 / 3)
    best, best_contact = None, 0.0
    for j, other in enumerate(fragments):
        if j == i or not _boxes_touch(small, other, tol):
            continue
        contact = 0.5 * (small.surface_area() + other.surface_area() - (small + other).surface_area())
        if contact > best_contact:
            best, best_contact = j, contact
    if best is None:
        raise FractureError(f"a fragment of {vols[i] / total_volume:.2e} of the volume touches no other")
    return i, best


def fracture(solid: mf.Manifold, num_pieces: int, rng: np.random.Generator, *, min_parts: int = 2,
             max_parts: int = 20, min_volume_fraction: float = 0.02, wall_noise: float = 0.0,
             wavelength: float = 0.35, roughness: float = 0.0):
    """Break ``solid`` into about ``num_pieces`` watertight, connected pieces.

    ``wall_noise`` curves the walls (0: planar Voronoi walls); ``roughness`` adds a fine octave
    to them (rough walls, :func:`noisy_halfspace`).

    Returns ``(pieces, seeds_Kx3)`` with ``pieces`` a list of ``(verts_Vx3, faces_Fx3)`` in
    the solid's frame, or ``None`` if fewer than ``min_parts`` pieces survive merging.
    Merging never unites two meshes (manifold3d's union of solids that share a face can leave
    vertices that coincide, which an OBJ reader merges into a non-manifold mesh): the merged
    seeds are grouped and the object is partitioned again (:func:`voronoi_pieces`).
    Raises :class:`FractureError` (the caller retries with the next random draw) if a piece,
    as written to OBJ and read back, is not one closed solid of at least
    ``min_volume_fraction`` of the object (:func:`~.meshutil.written_mesh_problem`).
    """
    seeds = interior_points(solid, num_pieces, rng)
    wall_seed = int(rng.integers(2**63))  # every re-partition draws the same walls
    total = solid.volume()
    groups, walls = [[k] for k in range(len(seeds))], {}
    while True:
        pieces = voronoi_pieces(solid, seeds, np.random.default_rng(wall_seed), wall_noise=wall_noise,
                                wavelength=wavelength, groups=groups, walls_cache=walls, roughness=roughness)
        fragments, owner = [], []
        for g, piece in enumerate(pieces):
            for c in components(piece, CRUMB_FRACTION * total):  # boolean crumbs are dropped
                fragments.append(c)
                owner.append(g)
        pair = next_merge(fragments, total, min_volume_fraction, max_parts)
        if pair is None:
            break
        a, b = sorted((owner[pair[0]], owner[pair[1]]))
        groups[a] = sorted(groups[a] + groups[b])
        del groups[b]
    if len(fragments) < min_parts:
        return None
    pieces = [to_arrays(f) for f in fragments]
    for k, (verts, faces) in enumerate(pieces):  # judge each piece as its file will be read
        problem = written_mesh_problem(verts, faces, min_volume_fraction * total)
        if problem:
            raise FractureError(f"piece {k}: {problem}")
    return pieces, seeds
