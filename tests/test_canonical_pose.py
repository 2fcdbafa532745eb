"""The canonical pose is a function of the shape (generator 1.3).

Every category has a rule (``CANONICAL_POSE_RULES``) that fixes the pose from the geometry
alone, up to the shape's own symmetries; ``canonical_pose_problem`` reads it off a mesh. Two
things are checked: every drawn object obeys its rule, and the rule rejects the other poses the
generator used to draw (a box standing on its long side, a bracket lying on its side, a stool
turned about z, ...), so the first check can fail. Before 1.3, 11 of 30 boxes, 16 of 30
brackets and 19 of 30 stools drawn here broke their rule.
"""
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from jax_assembly.data.meshutil import to_arrays
from jax_assembly.data.shapes import (CANONICAL_POSE_RULES, CATEGORIES, canonical_pose_problem,
                                      make_shape)

SEEDS = 24


def _verts(category, seed):
    return to_arrays(make_shape(category, np.random.default_rng([123, seed])))[0]


def test_every_category_has_a_rule():
    assert set(CANONICAL_POSE_RULES) == set(CATEGORIES)


@pytest.mark.parametrize("category", CATEGORIES)
def test_drawn_objects_are_in_their_canonical_pose(category):
    problems = [p for s in range(SEEDS) if (p := canonical_pose_problem(category, _verts(category, s)))]
    assert not problems, problems[:3]


def _turn(v, axis, degrees):
    return Rotation.from_euler(axis, degrees, degrees=True).apply(v)


# (category, the other pose the old generator drew or that a wrong rule would allow)
OTHER_POSES = [
    ("Box", lambda v: _turn(v, "x", 90)),          # standing on its long side
    ("Box", lambda v: _turn(v, "z", 90)),          # longest side along y
    ("Bracket", lambda v: _turn(v, "x", 90)),      # lying on its side
    ("Stool", lambda v: _turn(v, "z", 30)),        # legs turned about z
    ("Mug", lambda v: _turn(v, "z", 90)),          # handle on +y
    ("Mug", lambda v: _turn(v, "x", 90)),          # on its side
    ("Table", lambda v: _turn(v, "z", 90)),        # longer side along y
    ("Table", lambda v: _turn(v, "x", 180)),       # upside down
    ("Stool", lambda v: _turn(v, "y", 180)),       # upside down
    ("Column", lambda v: _turn(v, "z", 7)),        # star turned about z
    ("Vase", lambda v: _turn(v, "y", 90)),         # axis along x
    ("Ring", lambda v: _turn(v, "x", 60)),         # tilted
]


def _same_points(a, b, tol=1e-6):
    return float(cKDTree(a).query(b)[0].max()) < tol and float(cKDTree(b).query(a)[0].max()) < tol


@pytest.mark.parametrize("category,other", OTHER_POSES, ids=[f"{c}-{i}" for i, (c, _) in enumerate(OTHER_POSES)])
def test_other_poses_of_the_same_shape_are_rejected(category, other):
    # A turn that maps the object onto itself (a square table top, a 4-leg stool, a round
    # table about z) is one of its symmetries and says nothing; every other turned copy (about
    # the volume centroid, so still centred) must be rejected, and some must exist.
    informative = 0
    for s in range(8):
        v = _verts(category, s)
        moved = other(v)
        if _same_points(v, moved):
            continue
        informative += 1
        assert canonical_pose_problem(category, moved) is not None, f"{category} seed {s}: turned copy passes"
    assert informative >= 3


def test_l_bracket_longer_arm_lies_along_x():
    for s in range(40):
        v = _verts("Bracket", s)
        ext = v.max(0) - v.min(0)
        assert ext[0] >= ext[1] - 1e-9 or canonical_pose_problem("Bracket", v) is None
    mirrored = np.array([[0, 0, 0], [0.4, 0, 0], [0.4, 0.1, 0], [0.1, 0.1, 0], [0.1, 0.9, 0], [0, 0.9, 0]], float)
    prism = np.concatenate([mirrored, mirrored + [0, 0, 0.7]])
    assert "longer arm" in canonical_pose_problem("Bracket", prism)
    assert canonical_pose_problem("Bracket", prism[:, [1, 0, 2]]) is None


def test_unknown_category_is_rejected():
    with pytest.raises(ValueError, match="unknown category"):
        canonical_pose_problem("Spaceship", np.zeros((4, 3)))
