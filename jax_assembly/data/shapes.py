"""Procedural library of watertight everyday objects.

Every shape is drawn from a ``numpy.random.Generator`` and returned as a
``manifold3d.Manifold`` in the canonical frame: z up, centred at its volume centroid, largest
bounding-box side 1 (:func:`jax_assembly.data.meshutil.normalize_solid`). Thin walls are
built at least :data:`MIN_WALL` thick *after* normalisation, so cuts give well-formed pieces.

Surfaces of revolution (Bowl, Cup, Mug, Vase, Bottle, WineGlass, Plate, Jar, Ring) are 2-D
profiles in the (r, z) half-plane revolved about z; vessels are a solid outer profile minus its
inward offset, opened at the top. Non-rotational shapes (Box, Table, Stool, Bracket, Column)
are hulls, extrusions (optionally twisted and tapered, i.e. swept) and unions of primitives.
All booleans run in manifold3d, so every result is a closed, consistently oriented 2-manifold
with positive volume.
"""
from __future__ import annotations

import numpy as np
import manifold3d as mf
from scipy.interpolate import PchipInterpolator

from .meshutil import normalize_solid

__all__ = [
    "CATEGORIES",
    "REVOLUTION_CATEGORIES",
    "MIN_WALL",
    "CANONICAL_POSE_RULES",
    "make_shape",
    "category_builder",
    "canonical_pose_problem",
]

MIN_WALL = 0.035
"""Minimum wall / strut thickness after normalisation (largest bounding-box side 1)."""

_SEG = 40  # circular segments of revolved shapes: keeps objects at a few thousand faces
_PROFILE_PTS = 14


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _wall(rng, size):
    """Wall thickness for an object whose largest side will be about ``size``."""
    return _u(rng, 1.15, 1.7) * MIN_WALL * size


# ----------------------------------------------------------------------------- revolution
def _poly(points_Kx2) -> mf.CrossSection:
    return mf.CrossSection([np.asarray(points_Kx2, dtype=np.float64)])


def _rect(r0, z0, r1, z1) -> mf.CrossSection:
    return _poly([(r0, z0), (r1, z0), (r1, z1), (r0, z1)])


def _solid_profile(z_K, r_K) -> mf.CrossSection:
    """Region ``|r| <= r(z)`` (``z`` increasing), mirrored across the axis.

    Mirroring keeps the axis inside the polygon, so inward offsets do not shrink away from
    it; revolving uses only the ``r >= 0`` half.
    """
    right = np.stack([r_K, z_K], 1)
    left = right[::-1] * np.array([-1.0, 1.0])
    return _poly(np.concatenate([right, left]))


def _vessel_profile(z_K, r_K, wall) -> mf.CrossSection:
    """Open-topped shell of thickness ``wall`` under the outer curve ``r(z)``."""
    outer = _solid_profile(z_K, r_K)
    inner = outer.offset(-wall, mf.JoinType.Miter).simplify(1e-5)
    # Open the top: remove the cap directly above the cavity's flat top edge.
    pts = np.concatenate(inner.to_polygons())
    z_in = pts[:, 1].max()
    half = np.abs(pts[np.abs(pts[:, 1] - z_in) < 1e-9, 0]).max()
    opening = _rect(-half, z_in - 1e-6, half, z_K[-1] + 1.0)
    return (outer - inner - opening).simplify(1e-5)


# manifold3d renamed the segment-count keyword in 4.0 (``circular_segments`` -> ``quality``) but
# kept its position, so the three helpers below pass it positionally: one spelling for 3.x and 4.x.
def _revolve(section: mf.CrossSection, segments: int = _SEG) -> mf.Manifold:
    """Revolve an (r, z) section about z with ``segments`` facets around the axis."""
    return section.revolve(segments)


def _cylinder(height: float, radius: float, segments: int, center: bool = False) -> mf.Manifold:
    return mf.Manifold.cylinder(height, radius, -1.0, segments, center)


def _round_offset(section: mf.CrossSection, delta: float, segments: int) -> mf.CrossSection:
    return section.offset(delta, mf.JoinType.Round, 2.0, segments)


def _curve(z_knots, r_knots, n=_PROFILE_PTS):
    """Monotone cubic through knots, sampled at ``n`` heights: ``(z_n, r_n)``."""
    z = np.linspace(z_knots[0], z_knots[-1], n)
    return z, PchipInterpolator(z_knots, r_knots)(z)


def _bowl(rng):
    r_top, height = 0.5, _u(rng, 0.3, 0.55)
    r_foot, e = _u(rng, 0.25, 0.5) * r_top, _u(rng, 1.4, 3.0)
    s = np.linspace(0.0, 1.0, _PROFILE_PTS)
    r = r_foot + (r_top - r_foot) * (1.0 - (1.0 - s) ** e) ** (1.0 / e)
    return _revolve(_vessel_profile(s * height, r, _wall(rng, 1.0)))


def _cup_body(r_top, height, taper):
    """Straight tapered wall: ``(z_4, r_4)`` from ``taper * r_top`` at the base to ``r_top``."""
    return np.linspace(0, height, 4), np.linspace(r_top * taper, r_top, 4)


def _cup(rng):
    r_top, height = 0.5 * _u(rng, 0.65, 1.0), 1.0
    z, r = _cup_body(r_top, height, _u(rng, 0.6, 0.9))
    return _revolve(_vessel_profile(z, r, _wall(rng, 1.0)))


def _mug(rng):
    height = 1.0
    r = 0.5 * _u(rng, 0.6, 0.85)
    wall = _wall(rng, 1.3)
    z, rr = _cup_body(r, height, _u(rng, 0.9, 1.0))
    outer = _revolve(_solid_profile(z, rr))
    cavity = _revolve(_solid_profile(z, rr).offset(-wall, mf.JoinType.Miter)) + _revolve(
        _rect(0.0, height - 2 * wall, rr[-1] - wall, height + 1.0)
    )
    ring = _u(rng, 0.22, 0.3) * height  # handle centre-line radius
    tube = _u(rng, 0.55, 0.8) * wall * 1.2 + 0.02  # handle tube radius
    z_c = _u(rng, 0.45, 0.55) * height
    handle = (
        _revolve(mf.CrossSection.circle(tube, 16).translate((ring, 0.0)), 24)  # torus in the xy plane
        .rotate((90.0, 0.0, 0.0))  # now in the xz plane, centred at the origin
        .translate((r, 0.0, z_c))
    )
    return (outer + handle) - cavity


def _vase(rng):
    height, r_base = 1.0, _u(rng, 0.12, 0.2)
    knots_z = np.array([0.0, 0.3, 0.6, 0.85, 1.0]) * height
    belly, neck = _u(rng, 0.22, 0.33), _u(rng, 0.08, 0.14)
    knots_r = np.array([r_base, belly, _u(rng, 0.7, 1.0) * belly, neck, _u(rng, 1.0, 1.6) * neck])
    z, r = _curve(knots_z, knots_r)
    return _revolve(_vessel_profile(z, r, _wall(rng, 1.0)))


def _bottle(rng):
    height, r_body = 1.0, _u(rng, 0.13, 0.2)
    shoulder, r_neck = _u(rng, 0.5, 0.65), _u(rng, 0.055, 0.075)
    knots_z = np.array([0.0, shoulder, shoulder + 0.15, 0.85, 1.0]) * height
    knots_r = np.array([r_body, r_body, 0.5 * (r_body + r_neck), r_neck, r_neck])
    z, r = _curve(knots_z, knots_r)
    return _revolve(_vessel_profile(z, r, _u(rng, 1.0, 1.2) * MIN_WALL))


def _jar(rng):
    height, r_body = 1.0, _u(rng, 0.3, 0.42)
    r_neck = _u(rng, 0.65, 0.85) * r_body
    knots_z = np.array([0.0, 0.1, 0.7, 0.82, 1.0]) * height
    knots_r = np.array([0.92 * r_body, r_body, r_body, r_neck, r_neck])
    z, r = _curve(knots_z, knots_r)
    wall = _wall(rng, 1.0)
    lip = _rect(r_neck - 0.5 * wall, height - 1.2 * wall, r_neck + wall, height)
    return _revolve((_vessel_profile(z, r, wall) + lip).simplify(1e-5))


def _plate(rng):
    r_top, wall = 0.5, _wall(rng, 1.0)
    height, r_foot = _u(rng, 2.5, 4.0) * wall, _u(rng, 0.3, 0.45)
    z = np.array([0.0, 0.35, 0.7, 1.0]) * height
    r = np.array([r_foot, r_foot + 0.1, 0.5 * (r_foot + r_top) + 0.1, r_top])
    return _revolve(_vessel_profile(z, np.minimum(r, r_top), wall))


def _wine_glass(rng):
    height = 1.0
    r_foot, t_foot = _u(rng, 0.2, 0.3), _u(rng, 1.0, 1.5) * MIN_WALL
    r_stem, z_bowl = _u(rng, 0.022, 0.035), _u(rng, 0.35, 0.5) * height
    r_top, wall = _u(rng, 0.2, 0.3), _u(rng, 1.0, 1.2) * MIN_WALL
    s = np.linspace(0.0, 1.0, _PROFILE_PTS)
    e = _u(rng, 1.5, 2.5)
    r_bowl = r_stem + (r_top - r_stem) * (1.0 - (1.0 - s) ** e) ** (1.0 / e)
    bowl = _vessel_profile(z_bowl + s * (height - z_bowl), r_bowl, wall)
    stem = _rect(0.0, t_foot * 0.5, r_stem, z_bowl + wall)
    foot = _rect(0.0, 0.0, r_foot, t_foot)
    return _revolve(bowl + stem + foot)


def _ring(rng):
    radius = 0.5 - _u(rng, 0.06, 0.12)
    half = 0.5 - radius
    if rng.random() < 0.5:
        section = mf.CrossSection.circle(half, 20)
    else:
        section = mf.CrossSection.square((2 * half, _u(rng, 1.0, 2.5) * half), center=True)
    return _revolve(section.translate((radius, 0.0)), 48)


# ----------------------------------------------------------------------------- non-rotational
def _chamfer_box(size_3, bevel):
    hx, hy, hz = np.asarray(size_3) / 2.0
    pts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                c = np.array([sx * hx, sy * hy, sz * hz])
                for axis in range(3):
                    p = c.copy()
                    p[axis] -= np.sign(c[axis]) * bevel
                    pts.append(p)
    return mf.Manifold.hull_points(np.array(pts))


def _box(rng):
    # Sides sorted longest to shortest along x, y, z: a box that could stand on any of its faces
    # gets one canonical pose (longest side along x, shortest up), fixed by its shape alone.
    size = np.array([1.0, *sorted((_u(rng, 0.4, 1.0), _u(rng, 0.3, 1.0)), reverse=True)])
    kind = rng.integers(3)
    if kind == 0:  # bevelled box
        return _chamfer_box(size, _u(rng, 0.05, 0.2) * size.min())
    if kind == 1:  # rounded box with through holes
        r = _u(rng, 0.05, 0.15) * size[:2].min()
        body = (
            _round_offset(mf.CrossSection.square(tuple(size[:2] - 2 * r), center=True), r, 24)
            .extrude(size[2])
        )
        for _ in range(rng.integers(1, 4)):
            axis = int(rng.integers(3))
            others = [a for a in range(3) if a != axis]
            radius = _u(rng, 0.08, 0.22) * size[others].min()
            centre = np.zeros(3)
            for a in others:
                lim = size[a] / 2 - radius - 2 * MIN_WALL
                centre[a] = _u(rng, -lim, lim) if lim > 0 else 0.0
            hole = _cylinder(3.0, radius, 24, center=True)
            rot = {0: (0.0, 90.0, 0.0), 1: (90.0, 0.0, 0.0), 2: (0.0, 0.0, 0.0)}[axis]
            hole = hole.rotate(rot).translate(tuple(centre + np.array([0, 0, size[2] / 2])))
            body = body - hole
        return body
    wall = _wall(rng, 1.0)  # open-topped container
    outer = mf.Manifold.cube(tuple(size), center=True)
    inner = mf.Manifold.cube(tuple(size - 2 * wall), center=True).translate((0.0, 0.0, 2 * wall))
    return outer - inner


def _leg(bottom_3, top_3, radius):
    disc = _cylinder(1e-3, radius, 16)
    return mf.Manifold.batch_hull([disc.translate(tuple(bottom_3)), disc.translate(tuple(top_3))])


def _table(rng):
    width, depth, height = 1.0, _u(rng, 0.5, 1.0), _u(rng, 0.5, 0.85)
    t_top = _u(rng, 0.04, 0.07)
    leg_r = _u(rng, 0.03, 0.05)
    if rng.random() < 0.3:  # round pedestal table
        top = _cylinder(t_top, 0.5, 48).translate((0, 0, height - t_top))
        column = _cylinder(height, 1.5 * leg_r, 24)
        foot = _cylinder(t_top, _u(rng, 0.2, 0.3), 32)
        return top + column + foot
    top = mf.Manifold.cube((width, depth, t_top), center=True).translate((0, 0, height - t_top / 2))
    inset = _u(rng, 0.05, 0.12)
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (width / 2 - inset), sy * (depth / 2 - inset)
            splay = _u(rng, 0.0, 0.04)
            legs.append(_leg((x + sx * splay, y + sy * splay, 0.0), (x, y, height - t_top / 2), leg_r))
    return mf.Manifold.batch_boolean([top] + legs, mf.OpType.Add)


def _stool(rng):
    height, r_seat = 1.0, _u(rng, 0.25, 0.4)
    t_seat, leg_r = _u(rng, 0.06, 0.1), _u(rng, 0.035, 0.05)
    seat = _cylinder(t_seat, r_seat, 40).translate((0, 0, height - t_seat))
    n_legs = int(rng.integers(3, 5))
    phase = 0.0  # first leg along +x: the legs' azimuth is part of the canonical pose
    parts = [seat]
    r_top, r_bot = 0.7 * r_seat, _u(rng, 0.8, 1.1) * r_seat
    for k in range(n_legs):
        a = phase + 2 * np.pi * k / n_legs
        d = np.array([np.cos(a), np.sin(a)])
        parts.append(_leg((*(r_bot * d), 0.0), (*(r_top * d), height - t_seat / 2), leg_r))
    if rng.random() < 0.6:  # a rung ring joining the legs
        z_ring = _u(rng, 0.3, 0.45) * height
        frac = z_ring / (height - t_seat / 2)
        r_ring = r_bot + (r_top - r_bot) * frac
        rung = _revolve(mf.CrossSection.circle(0.7 * leg_r, 12).translate((r_ring, 0.0)), 40)
        parts.append(rung.translate((0, 0, z_ring)))
    return mf.Manifold.batch_boolean(parts, mf.OpType.Add)


def _bracket(rng):
    t = _u(rng, 0.06, 0.12)
    a, b = _u(rng, 0.4, 1.0), _u(rng, 0.4, 1.0)
    kind = int(rng.integers(4))
    if kind == 0:
        # An L with arms (a, b) is an L with arms (b, a) turned half a turn about its diagonal:
        # the longer arm always lies along x.
        a, b = max(a, b), min(a, b)
    rects = {
        0: [(0, 0, a, t), (0, 0, t, b)],  # L
        1: [(0, b - t, a, b), (a / 2 - t / 2, 0, a / 2 + t / 2, b)],  # T
        2: [(0, 0, a, t), (0, 0, t, b), (a - t, 0, a, b)],  # U
        3: [(0, 0, a, t), (0, b - t, a, b), (a / 2 - t / 2, 0, a / 2 + t / 2, b)],  # I-beam
    }[kind]
    section = mf.CrossSection.batch_boolean([_rect(*r) for r in rects], mf.OpType.Add)
    length = _u(rng, 0.6, 1.0)
    # One rule for every bracket: the extrusion axis is z (it used to lie on its side in half the
    # draws, two canonical poses a quarter turn apart for one shape).
    return section.extrude(length)


def _column(rng):
    n = int(rng.integers(3, 8))
    r_out, r_in = 0.5, _u(rng, 0.55, 0.85) * 0.5
    ang = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    rad = np.where(np.arange(2 * n) % 2 == 0, r_out, r_in)
    section = _poly(np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1))
    height = _u(rng, 0.6, 1.6)
    return mf.Manifold.extrude(
        section,
        height,
        n_divisions=12,
        twist_degrees=_u(rng, 0.0, 120.0),
        scale_top=(s := _u(rng, 0.5, 1.0), s),
    )


_BUILDERS = {
    "Bowl": _bowl,
    "Cup": _cup,
    "Mug": _mug,
    "Vase": _vase,
    "Bottle": _bottle,
    "WineGlass": _wine_glass,
    "Plate": _plate,
    "Jar": _jar,
    "Ring": _ring,
    "Box": _box,
    "Table": _table,
    "Stool": _stool,
    "Bracket": _bracket,
    "Column": _column,
}

CATEGORIES: tuple[str, ...] = tuple(_BUILDERS)
"""Category names (CamelCase, Breaking Bad everyday names where they exist)."""

REVOLUTION_CATEGORIES: tuple[str, ...] = ("Bowl", "Cup", "Vase", "Bottle", "WineGlass", "Plate", "Jar", "Ring")
"""Categories whose objects are surfaces of revolution about z (the Mug's handle breaks the
symmetry): their azimuth in the canonical frame is arbitrary, so no part shape determines it."""


def category_builder(category: str):
    """The raw builder ``rng -> Manifold`` of a category (unnormalised, z up)."""
    try:
        return _BUILDERS[category]
    except KeyError:
        raise ValueError(f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}") from None


def make_shape(category: str, rng: np.random.Generator) -> mf.Manifold:
    """Draw one watertight object of ``category`` in the canonical frame.

    Returns a ``manifold3d.Manifold`` with positive volume, a single connected component,
    z up, volume centroid at the origin and largest bounding-box side exactly 1.
    """
    solid = category_builder(category)(rng)
    if solid.is_empty() or solid.status() != mf.Error.NoError:
        raise RuntimeError(f"{category} builder produced an invalid solid ({solid.status()})")
    parts = solid.decompose()
    if len(parts) != 1:
        raise RuntimeError(f"{category} builder produced {len(parts)} components")
    return normalize_solid(solid)


CANONICAL_POSE_RULES: dict[str, str] = {
    **{c: "surface of revolution about z, opening (or foot) fixing up" for c in
       ("Bowl", "Cup", "Vase", "Bottle", "WineGlass", "Plate", "Jar")},
    "Ring": "surface of revolution about z",
    "Mug": "body revolved about z, the handle on +x",
    "Box": "sides sorted: longest along x, shortest along z",
    "Table": "top at the top, its longer side along x",
    "Stool": "seat at the top, a leg's foot on +x",
    "Bracket": "a prism along z; an L's longer arm along x",
    "Column": "a star prism along z, a point of its base on +x",
}
"""How each category's canonical pose follows from the object's shape alone.

Each rule leaves only the shape's own symmetries free (a box's half turns, a stool's turns by
one leg, any azimuth of a body of revolution), so two draws of one shape share one canonical
pose up to those symmetries. :func:`canonical_pose_problem` checks a mesh against its rule."""


def canonical_pose_problem(category: str, verts_Vx3, tol: float = 1e-6) -> str | None:
    """Why the vertices of a normalised object break its :data:`CANONICAL_POSE_RULES` entry.

    ``None`` when the object is in its canonical pose. The checks read the geometry only
    (bounding box, vertex rings, the feet), never the generator's parameters, so they hold
    for any object whose pose is a function of its shape and fail for one drawn in another
    pose: a box on its long side, a bracket on its side, a stool turned about z.
    """
    v = np.asarray(verts_Vx3, dtype=np.float64)
    category_builder(category)  # validates the name
    lo, hi = v.min(0), v.max(0)
    ext = hi - lo
    if category in REVOLUTION_CATEGORIES or category == "Mug":
        # The axis: the centroid for a body of revolution; for a mug (whose handle, in the x-z
        # plane on +x, shifts the centroid) the centre of the body's y-extent, one radius in
        # from its -x side. Every vertex ring is centred there.
        y_c, r_body = 0.5 * (hi[1] + lo[1]), 0.5 * ext[1]
        axis = np.array([lo[0] + r_body, y_c]) if category == "Mug" else np.zeros(2)
        rel = v[:, :2] - axis
        body = rel[rel[:, 0] <= 0]
        rad = np.hypot(body[:, 0], body[:, 1])
        if abs(body[:, 1].max() + body[:, 1].min()) > 1e-3 or abs(rad.max() - np.abs(body[:, 1]).max()) > 0.02:
            return f"{category}: not a body of revolution about z"
        if category == "Mug":
            far = rel[np.argmax(np.hypot(rel[:, 0], rel[:, 1]))]
            if far[0] <= 0 or abs(far[1]) > 0.25 * r_body:
                return f"Mug: the handle is not on +x (farthest vertex at {far.round(3)})"
        return None
    if category == "Box":
        if not (ext[0] >= ext[1] - tol and ext[1] >= ext[2] - tol):
            return f"Box: sides {ext.round(3)} not sorted longest x to shortest z"
        return None
    if category == "Table":
        if ext[0] < ext[1] - tol:
            return f"Table: top {ext[:2].round(3)} has its longer side along y"
        if _mass_low(lo, hi):
            return "Table: the top is not at the top"
        return None
    if category == "Bracket":
        levels = np.minimum(np.abs(v[:, 2] - lo[2]), np.abs(v[:, 2] - hi[2]))
        if levels.max() > tol:
            return "Bracket: not a prism along z (it lies on its side)"
        if _is_l_bracket(v) and ext[0] < ext[1] - tol:
            return f"Bracket: the L's longer arm lies along y ({ext[:2].round(3)})"
        return None
    if category == "Column":
        base = v[np.abs(v[:, 2] - lo[2]) < tol]
        rad = np.hypot(base[:, 0], base[:, 1])
        tips = base[rad > rad.max() - tol]
        if len(base) < 6 or not (np.abs(np.arctan2(tips[:, 1], tips[:, 0])) < 1e-3).any():
            return "Column: no point of its flat base star on +x"
        return None
    # Stool: the feet are the lowest vertices; one foot's centre lies on +x.
    feet = v[v[:, 2] < lo[2] + 1e-3]
    ang = np.arctan2(feet[:, 1], feet[:, 0])
    if not (np.abs(ang) < 0.2).any():
        return f"Stool: no foot on +x (feet at {np.degrees(np.unique(ang.round(1))).round(0)} deg)"
    if _mass_low(lo, hi):
        return "Stool: the seat is not at the top"
    return None


def _mass_low(lo, hi) -> bool:
    """A top-heavy object (a table's top, a stool's seat) has its volume centroid, the origin,
    well above the middle of its height (0.3 to 0.8 of the half-height in 60 draws each)."""
    return 0.5 * (hi[2] + lo[2]) > -0.1 * (hi[2] - lo[2])


def _is_l_bracket(v) -> bool:
    """An L profile: the base (z = min) section has six corners, one of them re-entrant."""
    base = v[np.abs(v[:, 2] - v[:, 2].min()) < 1e-9][:, :2]
    corners = np.unique(base.round(9), axis=0)
    return len(corners) == 6
