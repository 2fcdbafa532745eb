"""Headless rendering of part assemblies (3D panels); training curves are in :mod:`jax_assembly.plots`.

Everything here draws on ``matplotlib.figure.Figure`` objects attached to a
``FigureCanvasAgg`` directly, so no display is needed, ``pyplot`` is never
imported and the backend a user has chosen (``matplotlib.use`` /
``MPLBACKEND``) is left untouched.

Parts specs
-----------
A *parts spec* describes the parts drawn in one 3D panel. It is either

* an array of point clouds ``pts_PxNx3`` (numpy or jax), or
* a list of ``P`` parts, each a point cloud ``[N_i, 3]`` or a mesh (any object
  with ``vertices [V, 3]`` and ``faces [F, 3]``, e.g. ``trimesh.Trimesh``),

optionally with a boolean mask ``mask_P``; parts whose mask is ``False``
(padding) are not drawn and do not count towards the axis limits. Part ``i``
is always drawn in colour ``part_colors(P)[i]``, so a part keeps its colour
across panels. Poses follow the package convention: ``(R, t)`` maps ``x`` to
``R @ x + t``, so a posed point set is ``pts_Nx3 @ R.T + t``; z is up.
"""
from __future__ import annotations

import colorsys
import math
import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from .geometry import apply_pose

__all__ = [
    "ELEV",
    "AZIM",
    "part_colors",
    "part_bounds",
    "render_parts",
    "render_panels",
    "render_assembly_comparison",
]

ELEV = 25.0
"""Camera elevation (degrees) shared by every 3D panel."""
AZIM = -60.0
"""Camera azimuth (degrees) shared by every 3D panel."""

_TAB20 = (
    "#1f77b4", "#aec7e8", "#ff7f0e", "#ffbb78", "#2ca02c", "#98df8a", "#d62728", "#ff9896",
    "#9467bd", "#c5b0d5", "#8c564b", "#c49c94", "#e377c2", "#f7b6d2", "#7f7f7f", "#c7c7c7",
    "#bcbd22", "#dbdb8d", "#17becf", "#9edae5",
)
# The ten saturated tab20 colours first (= tab10), then their light companions,
# so that consecutive part indices never share a hue among the first ten.
_PALETTE = np.array([to_rgb(c) for c in _TAB20[0::2] + _TAB20[1::2]])
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def part_colors(n):
    """Fixed, deterministic per-part colours.

    Args:
      n: number of parts ``P``.

    Returns:
      ``colors_Px3`` float RGB in ``[0, 1]``. The first 10 are matplotlib's
      tab10, the next 10 the light tab20 companions, and any further colours
      walk the hue circle in golden-ratio steps. ``part_colors(m)`` is a prefix
      of ``part_colors(n)`` for ``m <= n``.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    extra = [
        colorsys.hsv_to_rgb((k * _GOLDEN) % 1.0, 0.65 + 0.3 * (k % 2), 0.85 - 0.25 * (k % 3 == 2))
        for k in range(max(n - len(_PALETTE), 0))
    ]
    return np.concatenate([_PALETTE[:n], np.reshape(extra, (-1, 3))], axis=0)


def _is_mesh(part):
    return hasattr(part, "vertices") and hasattr(part, "faces")


def _valid_parts(parts, mask):
    """``[(index, part)]`` of the unmasked parts; points become float ``[N, 3]`` arrays."""
    if not isinstance(parts, (list, tuple)):
        parts = np.asarray(parts)
        if parts.ndim != 3 or parts.shape[-1] != 3:
            raise ValueError(f"point parts must have shape [P, N, 3], got {list(parts.shape)}")
    if mask is None:
        mask = np.ones(len(parts), bool)
    mask = np.asarray(mask, bool)
    if mask.shape != (len(parts),):
        raise ValueError(f"mask must have shape [{len(parts)}], got {list(mask.shape)}")
    out = []
    for i, part in enumerate(parts):
        if not mask[i]:
            continue
        if not _is_mesh(part):
            part = np.asarray(part, float)
            if part.ndim != 2 or part.shape[-1] != 3:
                raise ValueError(f"part {i} must have shape [N, 3], got {list(part.shape)}")
        out.append((i, part))
    return out


def _bounds(valid):
    """``(lo_3, hi_3)`` of the finite points / vertices of ``[(index, part)]``, or ``None``."""
    xyz = [np.asarray(p.vertices, float) if _is_mesh(p) else p for _, p in valid]
    xyz = np.concatenate(xyz, axis=0) if xyz else np.zeros((0, 3))
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if len(xyz) == 0:
        return None
    return xyz.min(axis=0), xyz.max(axis=0)


def part_bounds(parts, mask=None):
    """Axis-aligned bounding box of the unmasked parts of a parts spec.

    Args:
      parts: a parts spec (``pts_PxNx3`` or a list of ``[N_i, 3]`` arrays / meshes).
      mask: optional ``mask_P``; ``False`` parts are ignored.

    Returns:
      ``(lo_3, hi_3)`` float arrays over the finite coordinates, or ``None``
      when no part (or no finite point) is valid.
    """
    return _bounds(_valid_parts(parts, mask))


def _view_dir(elev, azim):
    """Unit vector from the scene towards the camera (orthographic view)."""
    e, a = np.radians(elev), np.radians(azim)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _cloud_points(valid, colors):
    """Finite points ``[M, 3]`` of the point-cloud parts and their part colours ``[M, 3]``."""
    clouds = [(i, p) for i, p in valid if not _is_mesh(p)]
    xyz = np.concatenate([p for _, p in clouds] + [np.zeros((0, 3))], axis=0)
    rgb = np.concatenate([np.broadcast_to(colors[i], p.shape) for i, p in clouds] + [np.zeros((0, 3))], axis=0)
    finite = np.isfinite(xyz).all(axis=1)
    return xyz[finite], rgb[finite]


def _face_caps(counts, budget):
    """Faces kept per mesh: small meshes stay whole, the largest share what is left."""
    caps = np.zeros(len(counts), int)
    left = budget
    for j, i in enumerate(np.argsort(counts, kind="stable")):
        caps[i] = min(counts[i], left // (len(counts) - j))
        left -= caps[i]
    return caps


def _mesh_polys(valid, colors, max_faces, elev, azim):
    """Triangles ``[F, 3, 3]`` and Lambert-shaded RGB ``[F, 3]`` of the mesh parts."""
    meshes = [(i, p) for i, p in valid if _is_mesh(p)]
    caps = _face_caps([len(p.faces) for _, p in meshes], max_faces)
    rng = np.random.default_rng(0)
    light = _view_dir(elev + 30.0, azim + 20.0)
    tris, rgb = [], []
    for (i, mesh), cap in zip(meshes, caps):
        faces = np.asarray(mesh.faces, int).reshape(-1, 3)
        if cap < len(faces):
            faces = faces[np.sort(rng.choice(len(faces), cap, replace=False))]
        tri = np.asarray(mesh.vertices, float)[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
        # two-sided: fractured meshes need not have consistent winding
        shade = 0.45 + 0.55 * np.abs(normal @ light)
        tris.append(tri)
        rgb.append(colors[i] * shade[:, None])
    return tris, rgb


def render_parts(ax, parts, mask=None, title=None, *, bounds=None, point_size=4.0,
                 max_faces=20000, elev=ELEV, azim=AZIM):
    """Draw one parts spec into a 3D axes.

    Point clouds are drawn as one scatter of small markers (matplotlib sorts
    them back to front) whose colour darkens with distance from the camera;
    meshes as one Lambert-shaded ``Poly3DCollection`` (painter-sorted), with
    at most ``max_faces`` faces in total, subsampled deterministically. The
    view is orthographic from ``(elev, azim)``, the box is a cube around
    ``bounds`` (equal aspect ratio) and the axes are hidden.

    Args:
      ax: a 3D axes (``projection="3d"``), or ``None`` to create a 4x4 inch
        figure with an Agg canvas (``ax.figure``) holding one.
      parts: a parts spec: ``pts_PxNx3``, or a list of ``[N_i, 3]`` arrays or meshes.
      mask: optional ``mask_P``; ``False`` parts are not drawn.
      title: optional panel title.
      bounds: optional ``(lo_3, hi_3)`` box to frame instead of the parts' own
        :func:`part_bounds` (e.g. to share limits between panels).
      point_size: scatter marker area in points^2.
      max_faces: face budget for all meshes of the panel together; meshes
        below their fair share keep every face, larger ones are subsampled.
      elev, azim: camera angles in degrees.

    Returns:
      The axes drawn into.
    """
    if ax is None:
        fig = Figure(figsize=(4.0, 4.0))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(projection="3d")
    valid = _valid_parts(parts, mask)
    colors = part_colors(len(parts))
    toward_cam = _view_dir(elev, azim)

    xyz, rgb = _cloud_points(valid, colors)
    if len(xyz):
        depth = xyz @ toward_cam
        near = (depth - depth.min()) / max(np.ptp(depth), 1e-12)
        ax.scatter(*xyz.T, c=rgb * (0.55 + 0.45 * near)[:, None], s=point_size,
                   marker="o", linewidths=0, depthshade=False)

    tris, face_rgb = _mesh_polys(valid, colors, max_faces, elev, azim)
    if tris:
        face_rgb = np.concatenate(face_rgb, axis=0)
        ax.add_collection3d(Poly3DCollection(np.concatenate(tris, axis=0), facecolors=face_rgb,
                                             edgecolors=face_rgb, linewidths=0.3))

    if bounds is None:
        bounds = _bounds(valid)
    if bounds is None:  # nothing to draw: frame the unit cube
        bounds = (-np.ones(3), np.ones(3))
    lo, hi = (np.asarray(b, float) for b in bounds)
    center = (lo + hi) / 2
    half = max(float(np.max(hi - lo)) / 2, 1e-6) * 1.05
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
    ax.set_zlim(center[2] - half, center[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.25)
    ax.set_proj_type("ortho")
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    if title is not None:
        ax.set_title(title)
    return ax


def render_panels(path, panels, titles, suptitle=None, dpi=100, *, masks=None,
                  share_limits=None, panel_size=4.0, **render_kwargs):
    """Render parts specs side by side into one PNG.

    All panels use the same camera (``elev``/``azim`` from ``render_kwargs``,
    default :data:`ELEV`/:data:`AZIM`). The image is
    ``len(panels) * panel_size * dpi`` x ``panel_size * dpi`` pixels (W x H).

    Args:
      path: output PNG path (parent directories are created).
      panels: list of ``K`` parts specs (see the module docstring).
      titles: list of ``K`` panel titles.
      suptitle: optional title above all panels.
      dpi: resolution in pixels per inch.
      masks: optional list of ``K`` masks ``mask_P`` (or ``None``), one per panel.
      share_limits: optional panel indices (negative ones count from the
        end) that get one common box (the union
        of their bounds), e.g. ``(1, 2)`` for prediction and ground truth;
        other panels frame their own parts.
      panel_size: width and height of one panel in inches.
      **render_kwargs: passed to :func:`render_parts` (``point_size``,
        ``max_faces``, ``elev``, ``azim``).

    Returns:
      ``path``.
    """
    if len(titles) != len(panels):
        raise ValueError(f"got {len(panels)} panels but {len(titles)} titles")
    masks = [None] * len(panels) if masks is None else list(masks)
    if len(masks) != len(panels):
        raise ValueError(f"got {len(panels)} panels but {len(masks)} masks")
    share_limits = {range(len(panels))[k] for k in share_limits or ()}
    boxes = [part_bounds(panels[k], masks[k]) for k in sorted(share_limits)]
    boxes = [b for b in boxes if b is not None]
    shared = (np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)) if boxes else None

    fig = Figure(figsize=(panel_size * len(panels), panel_size), dpi=dpi)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.86 if suptitle else 0.92, wspace=0)
    for k, (parts, title) in enumerate(zip(panels, titles)):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        render_parts(ax, parts, masks[k], title,
                     bounds=shared if k in share_limits else None, **render_kwargs)
    if suptitle:
        fig.suptitle(suptitle)
    parent = os.path.dirname(os.fspath(path))
    if parent:
        os.makedirs(parent, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def _pose(pts_PxNx3, rot_Px3x3, trans_Px3):
    return apply_pose(np.asarray(rot_Px3x3), np.asarray(trans_Px3), np.asarray(pts_PxNx3))


def render_assembly_comparison(path, points_PxNx3, mask_P, rot_pred_Px3x3, trans_pred_Px3,
                               rot_gt_Px3x3, trans_gt_Px3, title=None, **panel_kwargs):
    """Three panels: input parts, prediction and ground truth.

    *input parts*: each valid part in its given orientation, recentred on its
    bounding-box centre and laid out in a row along x (spacing 1.1x the largest
    part extent) so that overlapping inputs stay visible. *prediction* and
    *ground truth*: the parts posed with ``x -> R @ x + t`` (``pts @ R.T + t``)
    by the predicted / ground-truth poses, framed by one shared box.

    Args:
      path: output PNG path.
      points_PxNx3: input part point clouds.
      mask_P: boolean mask of the real (non-padded) parts, or ``None``.
      rot_pred_Px3x3, trans_pred_Px3: predicted poses.
      rot_gt_Px3x3, trans_gt_Px3: ground-truth poses.
      title: optional suptitle.
      **panel_kwargs: passed to :func:`render_panels` (``dpi``, ``panel_size``, ...).

    Returns:
      ``path``.
    """
    pts = np.asarray(points_PxNx3, float)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape [P, N, 3], got {list(pts.shape)}")
    mask = np.ones(len(pts), bool) if mask_P is None else np.asarray(mask_P, bool)
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    extent = float(np.max(hi[mask] - lo[mask])) if mask.any() else 0.0
    slot = np.cumsum(mask) - 1  # valid parts fill consecutive slots
    offset = np.zeros_like(lo)
    offset[:, 0] = slot * 1.1 * extent
    spread = pts - ((lo + hi) / 2)[:, None] + offset[:, None]
    pred = _pose(pts, np.asarray(rot_pred_Px3x3, float), np.asarray(trans_pred_Px3, float))
    gt = _pose(pts, np.asarray(rot_gt_Px3x3, float), np.asarray(trans_gt_Px3, float))
    return render_panels(path, [spread, pred, gt], ["input parts", "prediction", "ground truth"],
                         suptitle=title, masks=[mask] * 3, share_limits=(1, 2), **panel_kwargs)
