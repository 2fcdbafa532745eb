"""Assemble a user's own fragment files: read, normalise jointly, predict, write results.

Used by ``bin/assemble``. Units: fragments may be in any units and any poses. The
training objects have their largest bounding-box side equal to 1, so the fragments are
rescaled to that size. The assembled object's size is estimated from the fragments
themselves, not from where they lie: each fragment's RMS radius about its own centroid
``r_i`` gives ``size = SIZE_PER_RADIUS * (sum_i r_i^3)^(1/3)``, with the constant
calibrated on the synthetic training objects. Fragments placed 1x or 6x as far apart
are therefore normalised, and assembled, identically. After assembly every pose is
converted back, so ``R @ x + t`` maps an input point ``x`` (input units) to its
assembled position (input units, about the centre of the input's bounding box).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import apply_pose

__all__ = ["AssemblyInputError", "FragmentSet", "SIZE_PER_RADIUS", "SMALL_SHARE", "fragment_radius", "assembled_size",
           "fragment_measure", "small_fragments", "small_fragment_warnings", "more_parts_hint", "piece_scores",
           "unplaced", "unplaced_warnings",
           "load_fragment_set", "assemble_fragments", "write_outputs"]

SIZE_PER_RADIUS = 2.21
"""Largest bounding-box side of an assembled object per unit of ``(sum_i r_i^3)^(1/3)``
(``r_i``: the fragments' RMS radii about their own centroids): the median over the
synthetic mating training objects (10th-90th percentile 1.86-2.98)."""

_SIZE_POINTS = 4096


def fragment_radius(frag) -> float:
    """RMS distance of a fragment's surface (area-weighted samples) or points from their centroid."""
    from .data import sample_fragment

    pts = frag.verts if frag.is_point_cloud else sample_fragment(frag, _SIZE_POINTS, np.random.default_rng(0))
    pts = np.asarray(pts, np.float64)
    return float(np.sqrt(np.mean(np.sum((pts - pts.mean(0)) ** 2, axis=1))))


def assembled_size(fragments) -> float:
    """Estimated largest bounding-box side of the assembled object (input units); it does not
    depend on where the fragments lie or how they are turned."""
    r = np.array([fragment_radius(f) for f in fragments])
    return float(SIZE_PER_RADIUS * np.cbrt(np.sum(r ** 3)))


SMALL_SHARE = 0.05
"""A fragment is far smaller than the rest when its measure (:func:`fragment_measure`) is below
this share of the median measure of the fragments of its kind (meshes, or point clouds)."""


def fragment_measure(frag) -> float:
    """How much of the object a fragment holds: a mesh's surface area (input units squared), a
    point cloud's number of points (clouds of one object share a sampling density)."""
    if frag.is_point_cloud:
        return float(len(frag.verts))
    v = np.asarray(frag.verts, np.float64)[np.asarray(frag.faces)]                      # F x 3 x 3
    return float(0.5 * np.sum(np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=-1)))


def small_fragments(fset, share: float = SMALL_SHARE) -> list:
    """``[(name, ratio)]``: the fragments whose :func:`fragment_measure` is below ``share`` of the
    median over the fragments of the same kind (meshes are compared with meshes by area, point
    clouds with point clouds by point count; a kind with one fragment has nothing to compare),
    with that ratio. A piece so small carries few of the model's points on its fracture surface and
    may not be placed: ``bin/assemble`` warns, naming it."""
    out = []
    for cloud in (False, True):
        idx = [i for i, f in enumerate(fset.fragments) if f.is_point_cloud == cloud]
        if len(idx) < 2:
            continue
        m = np.array([fragment_measure(fset.fragments[i]) for i in idx])
        med = float(np.median(m))
        out += [(fset.names[i], float(v / med)) for i, v in zip(idx, m) if med > 0 and v < share * med]
    return sorted(out, key=lambda x: fset.names.index(x[0]))


def small_fragment_warnings(fset, share: float = SMALL_SHARE) -> list:
    """One message per fragment of :func:`small_fragments`, naming it (``bin/assemble`` prints
    them; the fragment is still assembled)."""
    kind = {n: "point count" if f.is_point_cloud else "surface area" for n, f in zip(fset.names, fset.fragments)}
    return [f"fragment {name} is far smaller than the rest ({100 * ratio:.1f} % of the median fragment's "
            f"{kind[name]}, below {100 * share:g} %): few of the model's points fall on it, it may be misplaced"
            for name, ratio in small_fragments(fset, share)]


def more_parts_hint(num_parts: int) -> str:
    """What takes ``num_parts`` fragments: the best shipped checkpoint that does
    (:func:`jax_assembly.pretrained.best_for`), else the preset that trains for the fewest parts
    at least that many (``bin/train --config NAME``), else the most that any preset takes."""
    from . import presets
    from .pretrained import available, best_for, parts_range

    name = best_for(num_parts)
    if name is not None:
        lo, hi = parts_range(name)
        return f"the shipped checkpoint {name!r} takes {hi if lo == hi else f'{lo}..{hi}'} parts (--checkpoint {name})"
    most = max((parts_range(n)[1] for n in available()), default=0)
    sizes = sorted((presets.get(n).data.max_parts, n) for n in presets.NAMES)
    fit = [(m, n) for m, n in sizes if m >= num_parts]
    if fit:
        m, n = fit[0]
        return (f"no shipped checkpoint takes more than {most}; the preset {n!r} (not shipped) trains for up to {m}: "
                f"bin/train --config {n}, then --checkpoint runs/{n}")
    m, n = sizes[-1]
    return f"no shipped checkpoint (at most {most}) or preset (at most {m}, {n!r}) takes that many"


def piece_scores(names, placed_P, score_P) -> dict:
    """Per fragment (file name), whether the assembly placed it and its score, where the assembly
    gives them (the matching pipeline's :class:`jax_assembly.solve.Assembly`: ``placed`` joined to
    the anchor by accepted pairs, ``score`` the summed score of its accepted pairs): what
    :func:`write_outputs` adds to poses.json."""
    placed, score = np.asarray(placed_P, bool), np.asarray(score_P, np.float64)
    return {n: {"placed": bool(placed[i]), "score": float(score[i])} for i, n in enumerate(names)}


def unplaced(pieces: dict) -> list:
    """The fragments of :func:`piece_scores` that the assembly did not place (it matched them to
    no other fragment: they keep a pose that no accepted pair supports)."""
    return [n for n, p in pieces.items() if not p["placed"]]


def unplaced_warnings(pieces: dict) -> list:
    """One message per fragment that :func:`unplaced` names: the rest are assembled without it."""
    return [f"fragment {name} was not placed: it matched no other fragment (the rest are assembled; its score, "
            f"{pieces[name]['score']:g}, is in poses.json; it keeps the network's own pose)" for name in unplaced(pieces)]


class AssemblyInputError(ValueError):
    """The fragment folder cannot be assembled (the message says why)."""


@dataclass
class FragmentSet:
    names: list            # file names, the JSON keys
    fragments: list        # jax_assembly.data.Fragment, in input units
    center: np.ndarray     # [3] normalisation centre: the input's bounding-box centre (input units)
    scale: float           # input units per normalised unit: the estimated assembled size


def load_fragment_set(folder) -> FragmentSet:
    """Read every mesh / point-cloud file of ``folder`` (sorted by name) and the joint
    normalisation. Raises :class:`AssemblyInputError` naming the offending file."""
    from .data import MESH_SUFFIXES, POINT_SUFFIXES, DataError, read_fragment

    folder = Path(folder)
    if not folder.is_dir():
        raise AssemblyInputError(f"{folder}: not a folder of fragment files")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    supported = MESH_SUFFIXES + POINT_SUFFIXES
    unsupported = [p.name for p in files if p.suffix.lower() not in supported]
    if unsupported:
        raise AssemblyInputError(f"{folder}: unsupported file(s) {', '.join(unsupported)}; "
                                 f"expected meshes ({' '.join(MESH_SUFFIXES)}) or point clouds ({' '.join(POINT_SUFFIXES)})")
    if not files:
        raise AssemblyInputError(f"{folder}: no fragment files")
    frags = []
    for p in files:
        try:
            frags.append(read_fragment(p, check_manifold=False))
        except DataError as e:
            raise AssemblyInputError(str(e)) from None
    if len(frags) < 2:
        raise AssemblyInputError(f"{folder}: only one fragment ({files[0].name}); assembly needs at least two")
    flat = [p.name for p, f in zip(files, frags) if not fragment_radius(f) > 0]
    if flat:
        raise AssemblyInputError(f"{folder}: fragment(s) {', '.join(flat)} have no extent (a single point)")
    allv = np.concatenate([f.verts for f in frags])
    lo, hi = allv.min(0), allv.max(0)
    scale = assembled_size(frags)
    return FragmentSet([p.name for p in files], frags, (lo + hi) / 2, scale)


def assemble_fragments(params, config, fset: FragmentSet, seed: int = 0):
    """Poses in input units: ``(R [P, 3, 3], t [P, 3])`` (float64), the sampled normalised input
    points ``[P, N, 3]`` the model saw, and the fragments' :func:`piece_scores` where the model's
    solve reports them (:func:`jax_assembly.model.assemble_placement`; ``None`` for a model whose
    solve places every part)."""
    from .data import sample_fragment
    from .model import assemble_placement

    max_parts = config.data.max_parts
    P = len(fset.fragments)
    if P > max_parts:
        raise AssemblyInputError(f"{P} fragments, but this checkpoint ({config.name}) was trained for at most "
                                 f"{max_parts} parts; {more_parts_hint(P)}")
    rng = np.random.default_rng(seed)
    n = config.data.num_points
    pts = np.zeros((max_parts, n, 3), np.float32)
    for i, f in enumerate(fset.fragments):
        pts[i] = (sample_fragment(f, n, rng) - fset.center) / fset.scale
    mask = np.arange(max_parts) < P
    R, t, placed, score = assemble_placement(params, pts, mask, config)
    pieces = None if placed is None else piece_scores(fset.names, np.asarray(placed)[:P], np.asarray(score)[:P])
    R = np.asarray(R, np.float64)[:P]
    t = np.asarray(t, np.float64)[:P]
    # normalised: y_n = R x_n + t with x_n = (x - c) / s; in input units y = s y_n + c
    t_in = fset.scale * t + fset.center - np.einsum("pij,j->pi", R, fset.center)
    return R, t_in, pts[:P], pieces


def _posed(frag, R, t):
    return apply_pose(np.asarray(R, np.float64), np.asarray(t, np.float64), frag.verts)


def write_outputs(out_dir, fset: FragmentSet, R, t, checkpoint_name: str = "", render: bool = True,
                  pieces: dict | None = None):
    """Write ``assembled.ply`` (all parts, coloured), ``poses.json`` and ``before_after.png``;
    returns their paths. ``pieces`` (:func:`piece_scores`), where the assembly gives them, adds
    every fragment's ``placed`` and ``score`` to its entry and the list ``unplaced``."""
    import trimesh

    from .render import part_colors, render_panels

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colors = (np.asarray(part_colors(len(fset.fragments))) * 255).astype(np.uint8)
    meshes, clouds = [], []
    for i, f in enumerate(fset.fragments):
        v = _posed(f, R[i], t[i])
        rgba = np.concatenate([colors[i], [255]]).astype(np.uint8)
        if f.is_point_cloud:
            clouds.append((v, np.tile(rgba, (len(v), 1))))
        else:
            m = trimesh.Trimesh(v, f.faces, process=False)
            m.visual.face_colors = np.tile(rgba, (len(f.faces), 1))
            meshes.append(m)
    paths = {}
    if meshes:
        scene_mesh = trimesh.util.concatenate(meshes)
        paths["assembled_mesh"] = str(out / "assembled.ply")
        scene_mesh.export(paths["assembled_mesh"])
    if clouds:
        pc = trimesh.PointCloud(np.concatenate([c[0] for c in clouds]), colors=np.concatenate([c[1] for c in clouds]))
        paths["assembled_points"] = str(out / ("assembled_points.ply"))
        pc.export(paths["assembled_points"])
    poses = {
        "units": "input",
        "convention": "assembled = R @ x + t for every point x of the fragment, in its file's coordinates",
        "checkpoint": checkpoint_name,
        "poses": {name: {"R": R[i].tolist(), "t": t[i].tolist(), **(pieces or {}).get(name, {})}
                  for i, name in enumerate(fset.names)},
    }
    if pieces is not None:
        poses["unplaced"] = unplaced(pieces)
    paths["poses"] = str(out / "poses.json")
    with open(paths["poses"], "w") as fh:
        json.dump(poses, fh, indent=2)
    if render:
        after = []
        for i, f in enumerate(fset.fragments):
            v = _posed(f, R[i], t[i])
            after.append(trimesh.Trimesh(v, f.faces, process=False) if not f.is_point_cloud else v)
        before = [trimesh.Trimesh(f.verts, f.faces, process=False) if not f.is_point_cloud else f.verts
                  for f in fset.fragments]
        paths["picture"] = str(out / "before_after.png")
        render_panels(paths["picture"], [before, after], ["input fragments", "assembled"],
                      suptitle=checkpoint_name or None)
    return paths
