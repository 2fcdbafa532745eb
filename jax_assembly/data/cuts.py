"""Two-part cuts following the Neural Shape Mating (NSM) generator.

A cut surface is a heightfield ``z = f(x, y)`` on a ``100 x 100`` grid over ``[-0.5, 0.5]^2``
(the "cut frame"), thickened downwards into a slab and scaled uniformly by 3x the object's
bounding-box diagonal. The object gets a Haar-random rotation ``R0`` and a translation ``t0``
(uniform in ``[-0.1, 0.1]`` per axis) relative to the cut: in the cut frame it sits at
``R0 @ y + t0``. Part A = object ∩ slab, part B = object − slab. Instead of moving the object
we move the slab by the inverse pose, so both parts come out directly in the object's
canonical frame (same solids, no round-off from moving the object back).

A cut is accepted only if both parts are a single connected component and each holds at least
25 % of the object's volume (:func:`cut_acceptable`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import manifold3d as mf
import numpy as np

from .dataset import quaternion_matrix
from .meshutil import components, from_arrays, to_arrays, written_mesh_problem

__all__ = [
    "CUT_TYPES",
    "PAPER_CUT_TYPES",
    "GRID",
    "MIN_VOLUME_FRACTION",
    "draw_cut_params",
    "heightfield",
    "slab_arrays",
    "haar_rotation",
    "cut_acceptable",
    "CutResult",
    "slab_scale",
    "cut_in_two",
    "mating_cut",
]

GRID = 100
"""Heightfield resolution (grid points per side over ``[-0.5, 0.5]``)."""
CUT_TYPES = ("planar", "sine", "parabolic", "square", "pulse")
PAPER_CUT_TYPES = ("planar", "sine", "parabolic", "square")
"""The four cut types the paper's shape-mating benchmark uses."""
MIN_VOLUME_FRACTION = 0.25
"""NSM acceptance threshold: each part holds at least this fraction of the volume."""
MAX_OFFSET = 0.1
"""Largest per-axis translation of the object relative to the cut."""


def draw_cut_params(cut_type: str, rng: np.random.Generator) -> dict:
    """Random parameters of one cut function (the NSM ranges, in cut-frame units)."""
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    if cut_type == "planar":
        return {}
    if cut_type == "sine":
        return {"a": u(40, 60), "b": u(40, 60), "w": u(0.01, 0.02)}
    if cut_type == "parabolic":
        return {"a": u(5, 20), "b": u(5, 20)}
    if cut_type == "square":
        return {"h": u(0.01, 0.1), "t": u(0.1, 0.2)}
    if cut_type == "pulse":
        return {"h": u(0.01, 0.1), "w0": u(0.05, 0.1), "w1": u(0.05, 0.1)}
    raise ValueError(f"unknown cut type {cut_type!r}; choose from {', '.join(CUT_TYPES)}")


def heightfield(cut_type: str, params: dict, x, y):
    """Evaluate ``z = f(x, y)`` of a cut type (arrays broadcast; cut-frame units).

    planar ``5x + 8y``; sine ``w sin(a x + b y)``; parabolic ``a x^2 + b y^2``; square: a square
    wave along x of height ``h`` and period ``t`` (``h`` on the first half of each period, 0 on
    the second); pulse: one rectangular bump of height ``h`` over ``|x| < w0/2, |y| < w1/2``.
    """
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    p = params
    if cut_type == "planar":
        return 5.0 * x + 8.0 * y
    if cut_type == "sine":
        return p["w"] * np.sin(p["a"] * x + p["b"] * y)
    if cut_type == "parabolic":
        return p["a"] * x**2 + p["b"] * y**2
    if cut_type == "square":
        return np.where(np.mod(x / p["t"], 1.0) < 0.5, p["h"], 0.0)
    if cut_type == "pulse":
        return np.where((np.abs(x) < p["w0"] / 2) & (np.abs(y) < p["w1"] / 2), p["h"], 0.0)
    raise ValueError(f"unknown cut type {cut_type!r}; choose from {', '.join(CUT_TYPES)}")


def slab_arrays(z_GxG, lin_G, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed solid under a heightfield: ``(verts_Vx3, faces_Fx3)``, outward oriented.

    ``z_GxG[i, j]`` is the height at ``x = lin_G[i], y = lin_G[j]`` (``lin_G`` increasing).
    The solid runs from the surface down to a flat bottom ``depth`` below its lowest point.
    The bottom is a fan around a centre vertex, the four sides are vertical strips.
    """
    g = z_GxG.shape[0]
    lin = np.asarray(lin_G, np.float64)
    xx, yy = np.meshgrid(lin, lin, indexing="ij")
    top = np.stack([xx, yy, z_GxG], -1).reshape(-1, 3)
    idx = np.arange(g * g).reshape(g, g)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]  # CCW seen from +z
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    # boundary loop of the top grid, counter-clockwise seen from +z
    ring = np.concatenate([idx[:-1, 0], idx[-1, :-1], idx[:0:-1, -1], idx[0, :0:-1]])
    z_bot = z_GxG.min() - depth
    bottom = top[ring].copy()
    bottom[:, 2] = z_bot
    n_top, n_ring = len(top), len(ring)
    bot_idx = n_top + np.arange(n_ring)
    centre = n_top + n_ring
    verts = np.concatenate([top, bottom, [[lin.mean(), lin.mean(), z_bot]]])
    nxt = np.roll(np.arange(n_ring), -1)
    # side quads: ring[k] -> ring[k+1] on top, bottom below; outward faces
    faces.append(np.stack([ring, bot_idx, bot_idx[nxt]], -1))
    faces.append(np.stack([ring, bot_idx[nxt], ring[nxt]], -1))
    faces.append(np.stack([np.full(n_ring, centre), bot_idx[nxt], bot_idx], -1))  # bottom, -z
    return verts, np.concatenate(faces).astype(np.int64)


def haar_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform (Haar) random rotation: a normalised 4-D Gaussian quaternion -> float64 [3, 3]."""
    q = rng.standard_normal(4)
    return quaternion_matrix(q / np.linalg.norm(q))


def cut_acceptable(volumes, components, total_volume, min_fraction=MIN_VOLUME_FRACTION):
    """NSM acceptance rule for a two-part cut.

    Args:
      volumes: the two parts' volumes ``(vA, vB)``.
      components: their connected-component counts ``(nA, nB)``.
      total_volume: the uncut object's volume.
    Returns ``(ok, reason)``; ``reason`` is ``""`` when accepted.
    """
    if len(volumes) != 2 or len(components) != 2:
        return False, f"expected 2 parts, got {len(volumes)}"
    for name, v, n in zip("AB", volumes, components):
        if n != 1:
            return False, f"part {name} has {n} connected components"
        if v < min_fraction * total_volume:
            return False, f"part {name} holds {v / total_volume:.1%} < {min_fraction:.0%} of the volume"
    return True, ""


@dataclass
class CutResult:
    """One accepted two-part cut, in the object's canonical frame.

    ``parts``: ``[(verts_Vx3 float64, faces_Fx3 int64)] * 2`` (A then B); ``meta``: cut type,
    parameters, object pose relative to the cut, volumes, number of tries.
    """

    parts: list
    meta: dict = field(default_factory=dict)


def slab_scale(solid: mf.Manifold) -> float:
    """3x the bounding-box diagonal of ``solid``: the cut slab's scale."""
    lo, hi = np.asarray(solid.bounding_box()).reshape(2, 3)
    return 3.0 * float(np.linalg.norm(hi - lo))


def cut_in_two(solid: mf.Manifold, cut_type: str, params: dict, R0_3x3, t0_3):
    """Cut ``solid`` with a heightfield slab; returns ``(part_a, part_b)`` Manifolds.

    The object is posed at ``R0 @ y + t0`` relative to the cut frame; the slab is mapped back
    by the inverse pose, so the parts stay in the solid's own frame.
    """
    R0, t0 = np.asarray(R0_3x3, np.float64), np.asarray(t0_3, np.float64)
    scale = slab_scale(solid)
    # Only the grid window around the object matters: crop the 100 x 100 lattice to the
    # cells the posed object can reach (same heightfield there, ~10x fewer triangles).
    lo, hi = np.asarray(solid.bounding_box()).reshape(2, 3)
    reach = (np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))) + np.linalg.norm(t0)) / scale
    lin = np.linspace(-0.5, 0.5, GRID)
    keep = np.abs(lin) <= reach + 2.0 / (GRID - 1)
    lin = lin[keep] if keep.sum() >= 2 else lin
    xx, yy = np.meshgrid(lin, lin, indexing="ij")
    verts, faces = slab_arrays(scale * heightfield(cut_type, params, xx, yy), scale * lin, scale)
    verts = (verts - t0) @ R0  # y = R0^T (x - t0), rows
    slab = from_arrays(verts, faces)
    return solid ^ slab, solid - slab


def mating_cut(solid: mf.Manifold, cut_type: str, rng: np.random.Generator, max_tries: int = 50,
               min_fraction: float = MIN_VOLUME_FRACTION) -> CutResult | None:
    """Draw cuts of ``cut_type`` until one passes :func:`cut_acceptable` and both parts, as
    written to OBJ and read back, are single closed solids (:func:`~.meshutil.written_mesh_problem`).

    Each try draws fresh cut parameters, object rotation and offset from ``rng``. Returns the
    first accepted :class:`CutResult`, or ``None`` after ``max_tries`` rejections.
    """
    total = solid.volume()
    rejections = []
    for attempt in range(1, max_tries + 1):
        params = draw_cut_params(cut_type, rng)
        R0 = haar_rotation(rng)
        t0 = rng.uniform(-MAX_OFFSET, MAX_OFFSET, 3)
        parts = [components(p, 1e-9 * total) for p in cut_in_two(solid, cut_type, params, R0, t0)]
        vols = [sum(c.volume() for c in comps) for comps in parts]
        ok, reason = cut_acceptable(vols, [len(c) for c in parts], total, min_fraction)
        arrays = [to_arrays(comps[0]) for comps in parts] if ok else []
        for name, (verts, faces) in zip("AB", arrays):  # judge each part as its file will be read
            problem = written_mesh_problem(verts, faces, min_fraction * total)
            if problem:
                ok, reason = False, f"part {name}: {problem}"
                break
        if not ok:
            rejections.append(reason)
            continue
        meta = {
            "cut_type": cut_type,
            "cut_params": params,
            "object_rotation": R0.tolist(),
            "object_offset": t0.tolist(),
            "slab_scale": slab_scale(solid),
            "tries": attempt,
            "rejections": rejections,
            "object_volume": total,
            "piece_volumes": vols,
        }
        return CutResult(parts=arrays, meta=meta)
    return None
