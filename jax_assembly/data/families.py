"""Shape families with no category: random solids that teach what a fracture surface looks like.

The 14 categories of :mod:`.shapes` are everyday objects in an upright canonical pose. The
families here are generators of arbitrary solids: unions and differences of random primitives,
revolved random profiles, extruded random polygons with holes and bevels, smooth bumpy blobs,
thin-walled shells and joined pairs of primitives. Each family is a small function of a
``numpy.random.Generator`` and a few parameters (:data:`FAMILY_PARAMS`: default, allowed range or
names); :func:`make_family_shape` validates the parameters (a ``ValueError`` naming the
parameter and what it allows), builds the solid with manifold3d booleans, normalises it like
the categories in the frame it was built in (volume centroid at the origin, largest
bounding-box side 1, so lengths such as a shell's wall thickness are final), and turns it about
its centroid by a Haar random rotation drawn from the same generator (its bounding box in the
stored frame is then between 1/sqrt(3) and sqrt(3) on its largest side).

These shapes have no canonical pose: :data:`FAMILY_POSE_RULES` says ``"none"`` for each. The
random rotation makes that literal: the frame a shape is stored in is a uniformly random turn
of the frame it was built in, so its absolute orientation carries no information and only the
relative placement of its pieces (PA*) is learnable.

Every result is checked as the generator writes it: one closed, consistently oriented solid
when written to OBJ and read back (:func:`~.meshutil.written_mesh_problem`). A draw that fails
is redrawn from the same generator (deterministic), at most :data:`MAX_DRAWS` times.
"""
from __future__ import annotations

from dataclasses import dataclass

import manifold3d as mf
import numpy as np
from scipy.interpolate import PchipInterpolator

from .cuts import haar_rotation
from .meshutil import from_arrays, normalize_solid, to_arrays, written_mesh_problem
from .shapes import CATEGORIES, MIN_WALL

__all__ = [
    "FAMILIES",
    "FAMILY_DOCS",
    "FAMILY_PARAMS",
    "FAMILY_POSE_RULES",
    "PRIMITIVES",
    "MAX_DRAWS",
    "Param",
    "resolve_params",
    "parse_family_params",
    "make_family_shape",
    "is_family",
]

MAX_DRAWS = 20
"""Draws per shape before :func:`make_family_shape` gives up (a draw fails when its solid is
not one closed solid as written, or a difference left too little of it)."""

PRIMITIVES = ("box", "cylinder", "sphere", "torus", "wedge")
"""Primitives of the ``Primitives`` and ``Joined`` families."""


@dataclass(frozen=True)
class Param:
    """One family parameter: its default and what it allows (a closed range, or names)."""

    default: object
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()          # allowed names; the value is then a tuple of them (a subset)
    integer: bool = False
    doc: str = ""

    def allowed(self) -> str:
        if self.choices:
            return "a non-empty subset of " + ", ".join(self.choices)
        kind = "an integer" if self.integer else "a number"
        return f"{kind} in [{self.lo:g}, {self.hi:g}]"

    def check(self, family: str, name: str, value):
        """The validated value; ``ValueError`` naming the parameter and its range otherwise."""
        bad = ValueError(f"{family}: parameter {name!r}={value!r} is not allowed; expected {self.allowed()}")
        if self.choices:
            items = (value,) if isinstance(value, str) else tuple(value) if isinstance(value, (tuple, list)) else None
            if not items or any(not isinstance(v, str) or v not in self.choices for v in items):
                raise bad
            return tuple(dict.fromkeys(items))  # ordered, without repeats
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise bad
        if self.integer and float(value) != int(value):
            raise bad
        if not (np.isfinite(value) and self.lo <= value <= self.hi):
            raise bad
        return int(value) if self.integer else float(value)


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _poly(points_Kx2) -> mf.CrossSection:
    return mf.CrossSection([np.asarray(points_Kx2, dtype=np.float64)])


def _turned(solid: mf.Manifold, rot_3x3, centre_3=(0.0, 0.0, 0.0)) -> mf.Manifold:
    m = np.concatenate([np.asarray(rot_3x3, np.float64), np.asarray(centre_3, np.float64)[:, None]], 1)
    return solid.transform(m)


def _largest(solid: mf.Manifold) -> mf.Manifold:
    parts = solid.decompose()
    return max(parts, key=lambda p: p.volume()) if len(parts) > 1 else solid


# ----------------------------------------------------------------------------- primitives
def _primitive(kind: str, size: float, rng, segments: int) -> mf.Manifold:
    """One primitive of about ``size`` across, centred near the origin, axis-aligned."""
    if kind == "box":
        return mf.Manifold.cube(tuple(size * rng.uniform(0.35, 1.0, 3)), center=True)
    if kind == "cylinder":
        return mf.Manifold.cylinder(size * _u(rng, 0.4, 1.0), 0.5 * size * _u(rng, 0.35, 1.0), -1.0, segments, True)
    if kind == "sphere":
        return mf.Manifold.sphere(0.5 * size * _u(rng, 0.6, 1.0), segments)
    if kind == "torus":
        major = 0.5 * size * _u(rng, 0.55, 0.75)
        minor = major * _u(rng, 0.3, 0.5)
        return mf.CrossSection.circle(minor, max(8, segments // 2)).translate((major, 0.0)).revolve(segments)
    if kind == "wedge":  # a right-triangle prism
        a, b = size * _u(rng, 0.5, 1.0), size * _u(rng, 0.5, 1.0)
        depth = size * _u(rng, 0.35, 1.0)
        tri = _poly([(-a / 3, -b / 3), (2 * a / 3, -b / 3), (-a / 3, 2 * b / 3)])
        return tri.extrude(depth).translate((0.0, 0.0, -depth / 2))
    raise ValueError(f"unknown primitive {kind!r}; choose from {', '.join(PRIMITIVES)}")


def _surface_point(solid: mf.Manifold, rng) -> np.ndarray:
    """A random point on ``solid``'s surface (area-weighted triangle, uniform in it)."""
    verts, faces = to_arrays(solid)
    a, b, c = (verts[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    f = int(rng.choice(len(faces), p=area / area.sum()))
    r1, r2 = rng.random(2)
    s = np.sqrt(r1)
    return (1 - s) * a[f] + s * (1 - r2) * b[f] + s * r2 * c[f]


def _primitives(rng, count, subtract, kinds, segments):
    """Unions and differences of random primitives at random placements: each new primitive is
    centred on a random point of the solid so far (so the union stays connected), turned at
    random; with probability ``subtract`` it is carved out instead (a smaller one)."""
    solid = _primitive(str(rng.choice(kinds)), 1.0, rng, segments)
    for _ in range(count - 1):
        kind = str(rng.choice(kinds))
        carve = rng.random() < subtract
        size = _u(rng, 0.25, 0.5) if carve else _u(rng, 0.35, 0.8)
        prim = _turned(_primitive(kind, size, rng, segments), haar_rotation(rng), _surface_point(solid, rng))
        if carve:
            cut = _largest(solid - prim)
            if cut.volume() > 0.6 * solid.volume():  # a dent, not a demolition
                solid = cut
        else:
            solid = solid + prim
    return solid


# ----------------------------------------------------------------------------- revolved
def _revolved(rng, knots, hole, segments):
    """A random profile ``r(z)`` (a monotone cubic through ``knots`` random radii) revolved about
    z; with probability ``hole`` the profile stands off the axis (a bored, ring-like solid)."""
    height = _u(rng, 0.5, 1.5)
    z_k = np.linspace(0.0, height, knots)
    r_k = rng.uniform(0.15, 0.5, knots)
    z = np.linspace(0.0, height, 4 * knots)
    r = PchipInterpolator(z_k, r_k)(z)
    inner = 0.0
    if rng.random() < hole:
        inner = _u(rng, 0.2, 0.7) * (r.min() - MIN_WALL * 1.5)
        inner = max(inner, 0.0)
    right = np.stack([r, z], 1)
    left = np.stack([np.full_like(z, inner), z], 1)[::-1]
    return _poly(np.concatenate([right, left])).revolve(segments)


# ----------------------------------------------------------------------------- extruded
def _random_polygon(rng, vertices) -> np.ndarray:
    """A simple polygon star-shaped about the origin: sorted random angles, random radii."""
    ang = np.sort(rng.uniform(0.0, 2 * np.pi, vertices))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    if gaps.max() > np.pi * 0.9:  # keep the origin well inside: spread the angles out
        ang = np.linspace(0.0, 2 * np.pi, vertices, endpoint=False) + rng.uniform(-0.3, 0.3, vertices) * (
            2 * np.pi / vertices)
    rad = 0.5 * rng.uniform(0.45, 1.0, vertices)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


def _extruded(rng, vertices, holes, bevel, segments):
    """A random polygon with up to ``holes`` round or polygonal holes, extruded; ``bevel`` > 0
    chamfers every edge by that fraction of the thickness (a Minkowski sum with an octahedron)."""
    import shapely

    outline = _random_polygon(rng, vertices)
    section = _poly(outline)
    poly = shapely.Polygon(outline)
    wall = 1.5 * MIN_WALL
    placed = []
    for _ in range(holes):
        for _try in range(20):
            radius = _u(rng, 0.04, 0.14)
            centre = rng.uniform(outline.min(0), outline.max(0))
            point = shapely.Point(centre)
            if not poly.contains(point) or poly.exterior.distance(point) < radius + wall:
                continue
            if any(np.linalg.norm(centre - c) < radius + r + wall for c, r in placed):
                continue
            placed.append((centre, radius))
            sides = segments if rng.random() < 0.5 else int(rng.integers(3, 7))
            hole = mf.CrossSection.circle(radius, sides).rotate(_u(rng, 0.0, 360.0)).translate(tuple(centre))
            section = section - hole
            break
    thick = _u(rng, 0.15, 0.6)
    b = bevel * thick
    if b <= 0:
        return section.extrude(thick)
    core = section.offset(-b, mf.JoinType.Miter).extrude(thick - 2 * b).translate((0.0, 0.0, b))
    octa = mf.Manifold.hull_points(np.concatenate([np.eye(3), -np.eye(3)]) * b)
    return core.minkowski_sum(octa)


# ----------------------------------------------------------------------------- blob
def _blob_arrays(rng, amplitude, frequency, waves, subdivisions):
    """An icosphere pushed in and out along its radii by ``exp(amplitude * s(u))``, ``s`` a sum
    of ``waves`` random plane waves over the unit sphere of at most ``frequency`` cycles per
    radius (normalised to unit variance), then stretched along random axes. A star-shaped
    radial graph stays embedded (no self-intersection) whatever the noise."""
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = np.asarray(ico.vertices, np.float64)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    s = np.zeros(len(u))
    for _ in range(waves):
        d = rng.standard_normal(3)
        k = 2 * np.pi * _u(rng, 0.25, 1.0) * frequency
        s += np.sin(k * (u @ (d / np.linalg.norm(d))) + _u(rng, 0.0, 2 * np.pi))
    s *= np.sqrt(2.0 / waves)
    verts = u * np.exp(amplitude * s)[:, None] * rng.uniform(0.5, 1.0, 3)
    return verts, np.asarray(ico.faces, np.int64)


def _blob(rng, amplitude, frequency, waves, subdivisions):
    return from_arrays(*_blob_arrays(rng, amplitude, frequency, waves, subdivisions))


# ----------------------------------------------------------------------------- shell
_SHELL_BASES = ("ellipsoid", "box", "cylinder")


def _shell(rng, thickness, bases, openings, segments):
    """A thin-walled shell: a convex base solid (largest side 1) minus a copy of it scaled
    about its centre so that the wall is at least ``thickness`` thick everywhere (a point of a
    convex body's copy scaled by ``s`` about a centre at distance ``r`` from every face plane lies
    at least ``(1 - s) r`` inside the body), opened by
    ``openings`` planar cuts (one at the top; two: top and bottom, a tube)."""
    base = str(rng.choice(bases))
    ext = np.array([1.0, _u(rng, 0.45, 1.0), _u(rng, 0.45, 1.0)])
    if base == "ellipsoid":
        outer = mf.Manifold.sphere(0.5, segments).scale(tuple(ext))
    elif base == "box":
        outer = mf.Manifold.cube(tuple(ext), center=True)
    else:
        ext[1] = ext[0]
        outer = mf.Manifold.cylinder(ext[2], 0.5, -1.0, segments, True)
    verts, faces = to_arrays(outer)  # the facetted solid's own inradius about its centre (the origin)
    a, b, c = (verts[faces[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    inradius = float((np.einsum("ij,ij->i", normals, a) / np.linalg.norm(normals, axis=1)).min())
    scale = 1.0 - thickness / inradius
    inner = outer.scale((scale, scale, scale))
    solid = outer - inner
    # openings: cut away the caps beyond a plane normal to z, far enough in to reach the cavity
    half_in = 0.5 * scale * ext[2]
    depth = _u(rng, 0.15, 0.6) * half_in
    solid = solid.trim_by_plane((0.0, 0.0, -1.0), -(half_in - depth))
    if openings == 2:
        solid = solid.trim_by_plane((0.0, 0.0, 1.0), -(half_in - _u(rng, 0.15, 0.6) * half_in))
    return solid


# ----------------------------------------------------------------------------- joined
_JOINTS = ("L", "T", "Y")


def _bar(kind: str, length: float, width: float, rng, segments) -> mf.Manifold:
    """A bar along +x from 0 to ``length``: a box, a cylinder or a wedge prism of ``width``."""
    if kind == "cylinder":
        return mf.Manifold.cylinder(length, 0.5 * width, -1.0, segments).rotate((0.0, 90.0, 0.0))
    if kind == "wedge":
        tri = _poly([(0.0, -width / 2), (0.0, width / 2), (-width * 0.9, 0.0)]).translate((width * 0.45, 0.0))
        return tri.extrude(length).rotate((0.0, 90.0, 0.0))
    depth = width * _u(rng, 0.8, 1.6)
    return mf.Manifold.cube((length, width, depth)).translate((0.0, -width / 2, -depth / 2))


def _joined(rng, joints, width, bars, segments):
    """Two or three bars joined at one end or one middle: an L (two arms meeting at a corner at a
    random angle), a T (an arm standing on the middle of another) or a Y (three arms from one
    point, spread about 120 degrees, tilted out of the plane); the bars' cross-sections (box,
    cylinder or wedge) are drawn per arm and ``width`` is their thickness over their length."""
    joint = str(rng.choice(joints))

    def arm(length):
        return _bar(str(rng.choice(bars)), length, width * _u(rng, 0.8, 1.2), rng, segments)

    a, b = _u(rng, 0.6, 1.0), _u(rng, 0.4, 1.0)
    if joint == "L":
        ang = _u(rng, 60.0, 120.0)
        w0 = width
        first = arm(a).translate((-w0 / 2, 0.0, 0.0))
        return first + arm(b).translate((-w0 / 2, 0.0, 0.0)).rotate((0.0, 0.0, ang))
    if joint == "T":
        stem = arm(b).rotate((0.0, 0.0, _u(rng, 70.0, 110.0)))
        return arm(a).translate((-a / 2, 0.0, 0.0)) + stem
    parts = []
    for k in range(3):
        az = 120.0 * k + _u(rng, -20.0, 20.0)
        el = _u(rng, -25.0, 25.0)
        parts.append(arm(_u(rng, 0.4, 0.8)).translate((-width / 2, 0.0, 0.0)).rotate((0.0, el, az)))
    return mf.Manifold.batch_boolean(parts, mf.OpType.Add)


# ----------------------------------------------------------------------------- registry
FAMILY_PARAMS: dict[str, dict[str, Param]] = {
    "Primitives": {
        "count": Param(5, 2, 10, integer=True, doc="primitives combined"),
        "subtract": Param(0.3, 0.0, 0.8, doc="chance that a primitive after the first is carved out"),
        "kinds": Param(PRIMITIVES, choices=PRIMITIVES, doc="primitives drawn from"),
        "segments": Param(24, 8, 64, integer=True, doc="facets around round primitives"),
    },
    "Revolved": {
        "knots": Param(6, 3, 12, integer=True, doc="random radii of the profile"),
        "hole": Param(0.3, 0.0, 1.0, doc="chance that the profile stands off the axis (bored through)"),
        "segments": Param(32, 8, 128, integer=True, doc="facets around the axis"),
    },
    "Extruded": {
        "vertices": Param(9, 3, 32, integer=True, doc="corners of the random polygon"),
        "holes": Param(2, 0, 4, integer=True, doc="most holes through it"),
        "bevel": Param(0.15, 0.0, 0.3, doc="chamfer, a fraction of the thickness (0: sharp edges)"),
        "segments": Param(20, 8, 64, integer=True, doc="facets of round holes"),
    },
    "Blob": {
        "amplitude": Param(0.25, 0.0, 0.6, doc="log-radius amplitude of the bumps"),
        "frequency": Param(0.8, 0.25, 3.0, doc="most cycles of a bump wave per radius"),
        "waves": Param(6, 1, 16, integer=True, doc="random plane waves summed"),
        "subdivisions": Param(3, 1, 4, integer=True, doc="icosphere subdivisions (3: 1280 faces)"),
    },
    "Shell": {
        "thickness": Param(0.06, MIN_WALL, 0.15, doc="least wall thickness (largest side 1)"),
        "bases": Param(_SHELL_BASES, choices=_SHELL_BASES, doc="convex solids hollowed"),
        "openings": Param(1, 1, 2, integer=True, doc="planar openings (2: a tube)"),
        "segments": Param(32, 8, 96, integer=True, doc="facets around round bases"),
    },
    "Joined": {
        "joints": Param(_JOINTS, choices=_JOINTS, doc="how the bars meet"),
        "width": Param(0.22, 0.12, 0.4, doc="bar thickness over its length"),
        "bars": Param(("box", "cylinder", "wedge"), choices=("box", "cylinder", "wedge"), doc="bar cross-sections"),
        "segments": Param(20, 8, 64, integer=True, doc="facets around round bars"),
    },
}
"""Each family's parameters: default and allowed range (numbers) or names (a subset)."""

_FAMILY_BUILDERS = {
    "Primitives": _primitives,
    "Revolved": _revolved,
    "Extruded": _extruded,
    "Blob": _blob,
    "Shell": _shell,
    "Joined": _joined,
}

FAMILIES: tuple[str, ...] = tuple(_FAMILY_BUILDERS)
"""Family names (CamelCase; none is a category name)."""

FAMILY_DOCS: dict[str, str] = {
    "Primitives": "unions and differences of random boxes, cylinders, spheres, tori and wedges at random placements",
    "Revolved": "a random monotone-cubic profile revolved about an axis, sometimes bored through",
    "Extruded": "a random star-shaped polygon with round or polygonal holes, extruded, edges chamfered",
    "Blob": "a smooth, low-frequency bumpy blob (an icosphere displaced along its radii, stretched)",
    "Shell": "a thin-walled shell: a hollowed ellipsoid, box or cylinder opened by one or two planar cuts",
    "Joined": "two or three bars (box, cylinder or wedge sections) joined as an L, T or Y",
}
"""One line per family: what it draws."""

FAMILY_POSE_RULES: dict[str, str] = {name: "none" for name in FAMILIES}
"""Canonical-pose rule of each family: ``"none"`` (stored at a random rotation of its
construction frame; only the pieces' relative placement is defined)."""

assert not set(FAMILIES) & set(CATEGORIES), "a family name must not be a category name"


def is_family(name: str) -> bool:
    return name in _FAMILY_BUILDERS


def _check_family(family: str) -> None:
    if family not in _FAMILY_BUILDERS:
        raise ValueError(f"unknown family {family!r}; choose from {', '.join(FAMILIES)}")


def resolve_params(family: str, params: dict | None = None) -> dict:
    """A family's full parameter set: the defaults overridden by ``params``, each validated.

    Raises ``ValueError`` naming the family and the parameter for an unknown name (listing the
    allowed ones) or a value outside its range or names.
    """
    _check_family(family)
    spec = FAMILY_PARAMS[family]
    params = dict(params or {})
    unknown = sorted(set(params) - set(spec))
    if unknown:
        raise ValueError(f"{family}: unknown parameter {unknown[0]!r}; allowed: {', '.join(spec)}")
    return {name: p.check(family, name, params.get(name, p.default)) for name, p in spec.items()}


def parse_family_params(assignments) -> dict[str, dict]:
    """``["Blob.amplitude=0.4", "Primitives.kinds=box,sphere"]`` -> ``{family: {name: value}}``.

    Numbers are parsed as numbers, a comma-separated list as a tuple of names. Raises
    ``ValueError`` for a malformed item or an unknown family or parameter.
    """
    out: dict[str, dict] = {}
    for item in assignments or ():
        key, sep, text = str(item).partition("=")
        family, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ValueError(f"family parameter {item!r}: expected Family.name=value, e.g. Blob.amplitude=0.4")
        _check_family(family)
        spec = FAMILY_PARAMS[family].get(name)
        if spec is None:
            raise ValueError(f"{family}: unknown parameter {name!r}; allowed: {', '.join(FAMILY_PARAMS[family])}")
        text = text.strip()
        if spec.choices:
            value = tuple(v.strip() for v in text.split(",") if v.strip())
        else:
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"{family}: parameter {name!r}={text!r} is not allowed; expected "
                                 f"{spec.allowed()}") from None
        out.setdefault(family, {})[name] = value
    for family, params in out.items():
        resolve_params(family, params)  # validates the values
    return out


def make_family_shape(family: str, rng: np.random.Generator, params: dict | None = None) -> mf.Manifold:
    """Draw one watertight solid of ``family`` (see :data:`FAMILY_DOCS`).

    The solid is normalised in the frame it was built in (volume centroid at the origin, largest
    bounding-box side 1) and then turned about its centroid by a Haar-random rotation (its
    canonical pose is ``"none"``; rotation keeps every length, so walls keep their thickness). A
    draw that is not
    one closed solid as written to OBJ is redrawn from ``rng``; ``RuntimeError`` after
    :data:`MAX_DRAWS` draws. ``ValueError`` for an unknown family or a bad parameter.
    """
    resolved = resolve_params(family, params)
    build = _FAMILY_BUILDERS[family]
    problem = ""
    for _ in range(MAX_DRAWS):
        solid = build(rng, **resolved)
        rot = haar_rotation(rng)
        if solid.is_empty() or solid.status() != mf.Error.NoError:
            problem = f"invalid solid ({solid.status()})"
            continue
        parts = solid.decompose()
        if len(parts) != 1:
            problem = f"{len(parts)} components"
            continue
        solid = _turned(normalize_solid(solid), rot)
        problem = written_mesh_problem(*to_arrays(solid))
        if not problem:
            return solid
    raise RuntimeError(f"{family}: no valid solid in {MAX_DRAWS} draws (last: {problem})")
