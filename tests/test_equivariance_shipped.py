"""SE(3) equivariance of the SHIPPED weights in their exact shipped configuration, on the
stored held-out samples (``jax_assembly/pretrained/<name>/samples.npz``), every part turned
by its own random rotation and moved by its own shift at once.

The contract (``ja.assemble``): moving part ``p``'s input points by ``x -> Q x + s`` turns
its pose into ``R Q^T`` (and the translation with it) and leaves every assembled point where
it was; the other parts' poses do not change.

Two things in the network are not smooth functions of the input, and the tolerances follow
them rather than one machine's output:

* The PCA frame of a part (``geometry.pca_frame``) is an eigen-decomposition; a float32
  rounding of the part's covariance moves its axes by about that rounding divided by the
  relative gap between the eigenvalues. Surfaces of revolution (8 of the 14 categories:
  cylinder, ring and bowl pieces) have two nearly equal eigenvalues, so the tolerance is
  divided by each part's own relative gap.
* The kNN graph: a part whose ``k``-th and ``(k+1)``-th nearest distances agree to a float32
  rounding can swap that neighbour when it is turned, a discrete change of the input graph
  (not of the frame). Such parts are detected by computing the graph the encoder builds,
  before and after the move, and are reported and counted, not held to the tolerance.

The tolerance is the worst case of float32 roundings along the network
(:func:`jax_assembly.testing.float32_atol`, ``DEPTH`` layers of sums of ``N`` terms) times
``1 / gap``: 4.9e-4 / gap, far below what a broken contract gives (a transposed rotation, a
frame of the wrong handedness, a frame-free network: errors of 1 to 2.8). The error
distribution by the eigenvalue gap is printed (``pytest -s``). On the generator-1.3 samples:
mating, largest error 5.9e-5 over 56 parts (5.9e-5 at the one gap below 0.02, 2.7e-5 at
gaps 0.02-0.05); fracture, 1.6e-4 over 130 parts (7.4e-5 below 0.02, 6.0e-5 at 0.02-0.05);
squeezed to gaps 1e-2 / 3e-3, at most 8.3e-4 (both models), against tolerances of 0.05 and
0.16 there; no part changed its kNN graph (on the generator-1.2 samples 2 of 56 mating parts
did, the worst by 0.12); the frame-free network: median 2.8.

``mating_object`` (``mating_contact``'s network, then the greedy assembly of the parts by their
contact points and the object stage) is checked in two steps. Its network (the poses before
the geometric solve, ``forward(..., refine=False)``) is held to the tolerance above. The greedy
assembly and the object stage make discrete choices (the top contact points, the best of 48
starts per pair, the union's kNN graph) that a rounding-sized difference can flip: on the
reference input, moving the points by 4 float32 roundings changed the final rotations by up
to 7.7e-2 while every part's chamfer to the unmoved assembly stayed below 3.0e-4. So the final
poses are held to the part-accuracy threshold: each part's points, assembled from the turned
input and from the original one, lie within chamfer 1e-2 of each other (the metric's "same
placement"; measured: at most 3.8e-7 on the stored samples, 6.6e-5 on the squeezed ones). A
broken contract moves them far more: an object stage that reads the parts' unposed input
instead of their assembly gives a chamfer of 2.1. With its greedy assembly (about a second per
sample) the final poses are checked on one stored sample per category.
"""
import dataclasses
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jax_assembly as ja
from jax_assembly.model import moves_network_poses
from jax_assembly import geometry, graph
from jax_assembly.pretrained import pretrained_path
from jax_assembly.testing import FLOAT32_EPS as EPS, float32_atol

NAMES = ("mating", "fracture", "mating_object")   # mating_object runs mating_contact's network and the greedy assembly first
DEPTH = 8  # centring, covariance and eigh, two edge convolutions, the point layer, pooling, read-out, the SVD head


@pytest.fixture(scope="module", params=NAMES)
def shipped(request):
    params, config = ja.load_checkpoint(request.param)
    s = dict(np.load(os.path.join(os.path.dirname(pretrained_path(request.param)), "samples.npz")))
    return request.param, params, config, s


def _move_every_part(pts, seed):
    rng = np.random.default_rng(seed)
    B, P = pts.shape[:2]
    Q = Rotation.random(B * P, random_state=rng).as_matrix().reshape(B, P, 3, 3)
    shift = 0.5 * rng.normal(size=(B, P, 3))
    moved = np.einsum("bpij,bpnj->bpni", Q, pts.astype(np.float64)) + shift[:, :, None]
    return Q, moved.astype(np.float32)


def _graphs(pts, k):
    """The kNN graphs the encoder builds: on each part centred on its point mean (as ``forward``)."""
    def one(x):
        return jnp.sort(graph.knn(x, k), axis=-1)
    p = jnp.asarray(pts, jnp.float32)
    centred = p - jnp.mean(p, axis=-2)[..., None, :]
    return np.asarray(jax.jit(jax.vmap(jax.vmap(one)))(centred))


def _relative_gap(pts):
    """Smallest gap between the eigenvalues of each part's covariance, over the largest."""
    c = pts.astype(np.float64) - pts.astype(np.float64).mean(-2, keepdims=True)
    w = np.linalg.eigvalsh(np.einsum("...ni,...nj->...ij", c, c) / c.shape[-2])
    return np.min(np.diff(w, axis=-1), axis=-1) / np.maximum(w[..., -1], 1e-30)


def _network_poses(params, pts, mask, config):
    """The network's own poses, before any geometric solve or object stage."""
    out = jax.jit(lambda p, x, m: ja.forward(p, x, m, config, refine=False))(params, jnp.asarray(pts), jnp.asarray(mask))
    return out["rot"], out["trans"]


def _errors(params, config, pts, mask, Q, moved, poses=ja.assemble):
    """Per part: ``|R' Q - R|_F`` and the RMS change of its assembled points, both float64; and the
    assembled points of both runs. ``poses``: ``ja.assemble`` or :func:`_network_poses`."""
    R, t = (np.asarray(a, np.float64) for a in poses(params, pts, mask, config))
    R2, t2 = (np.asarray(a, np.float64) for a in poses(params, moved, mask, config))
    chex.assert_shape([R, R2], pts.shape[:2] + (3, 3))
    rot = np.linalg.norm(R2 @ Q - R, axis=(-1, -2))
    a = np.einsum("bpij,bpnj->bpni", R, pts) + t[:, :, None]
    b = np.einsum("bpij,bpnj->bpni", R2, moved) + t2[:, :, None]
    return rot, np.sqrt(np.mean(np.sum((a - b) ** 2, -1), -1)), a, b


def _tolerance(gap, N):
    """float32 roundings along the network, worst case (``DEPTH`` layers, sums of ``N``
    terms: :func:`jax_assembly.testing.float32_atol`, rotations have entries of size 1), amplified by
    the PCA frame's conditioning ``1 / gap``."""
    return np.vectorize(lambda g: float32_atol(1.0, depth=DEPTH, width=N, conditioning=1.0 / max(g, EPS)))(gap)


def _report(name, what, gap, rot, same_graph):
    bins = [(0.0, 0.02), (0.02, 0.05), (0.05, 0.1), (0.1, np.inf)]
    print(f"\n{name} ({what}): pose error |R'Q - R|_F by the relative eigenvalue gap "
          f"(parts with an unchanged kNN graph; {int(np.sum(~same_graph))} of {len(rot)} changed theirs)")
    for lo, hi in bins:
        sel = (gap >= lo) & (gap < hi) & same_graph
        if sel.any():
            q = np.quantile(rot[sel], [0.5, 0.9, 1.0])
            print(f"  gap {lo:.2f}-{hi:.2f}: {int(sel.sum()):3d} parts, median {q[0]:.1e}, 90% {q[1]:.1e}, max {q[2]:.1e}")
    if (~same_graph).any():
        print(f"  changed graph: max {rot[~same_graph].max():.2e}")


def _check(name, what, params, config, pts, mask, seed, final=slice(None)):
    """The contract for every valid part: the network's poses to the float32 tolerance (parts
    whose kNN graph changed are counted, not held to it); for a model with a geometric solve
    or an object stage, its final poses to the part-accuracy threshold, on the samples
    ``final`` picks. Returns the gaps and pose errors of the network's poses on the parts held
    to the tolerance."""
    from jax_assembly.metrics import PA_THRESHOLD
    Q, moved = _move_every_part(pts, seed)
    solves = moves_network_poses(config)
    rot, pt, assembled, assembled_moved = _errors(params, config, pts, mask, Q, moved,
                                                  _network_poses if solves else ja.assemble)
    k = config.model.k
    same = np.all(_graphs(pts, k) == _graphs(moved, k), axis=(-1, -2))
    gap = _relative_gap(pts)
    m = np.asarray(mask, bool)
    assert (m & same).sum() >= 0.8 * m.sum(), f"{name}: {int((m & ~same).sum())} of {int(m.sum())} parts changed their kNN graph"
    _report(name, what, gap[m], rot[m], same[m])
    tol = _tolerance(gap, pts.shape[-2])
    size = np.max(np.abs(assembled[m]))
    ok = m & same
    worst = np.argmax(np.where(ok, rot / tol, -1.0))
    assert np.all(rot[ok] <= tol[ok]), (f"{name} ({what}): pose error {rot.flat[worst]:.3g} > {tol.flat[worst]:.3g} "
                                        f"at relative gap {gap.flat[worst]:.3g}")
    assert np.all(pt[ok] <= tol[ok] * size), np.max(pt[ok] / (tol[ok] * size))
    assert np.all(np.isfinite(rot[m])) and np.all(np.isfinite(pt[m]))
    if solves:
        _, _, a, b = _errors(params, config, pts[final], mask[final], Q[final], moved[final])
        cd = np.asarray(geometry.chamfer_distance(a.astype(np.float32), b.astype(np.float32)))[m[final]]
        print(f"{name} ({what}): final poses, per-part chamfer between the two assemblies: max {cd.max():.2e}")
        assert np.all(cd < PA_THRESHOLD), f"{name} ({what}): final poses moved: chamfer {cd.max():.3g}"
    return gap[ok], rot[ok]


def test_shipped_weights_are_equivariant_on_the_stored_samples(shipped):
    name, params, config, s = shipped
    # mating_object's greedy assembly costs about a second per sample, run twice: its final poses
    # on every fourth stored sample (7 of the 28, 7 categories) instead of all
    final = slice(None, None, 4) if config.model.refine_greedy else slice(None)
    gap, rot = _check(name, "stored samples", params, config, s["points"], s["mask"], seed=0, final=final)
    assert (gap < 0.05).sum() >= 3, "the stored samples hold parts with nearly equal eigenvalues"


def _squeeze_to_gap(pts_Nx3, gap):
    """The part stretched along its principal axes (a linear map, no other change) so that
    its two closest eigenvalues differ by ``gap`` of the largest: a ring or cylinder piece
    whose PCA frame is barely defined."""
    x = pts_Nx3.astype(np.float64) - pts_Nx3.astype(np.float64).mean(0)
    w, E = np.linalg.eigh(x.T @ x / len(x))
    target = w.copy()
    if w[1] - w[0] < w[2] - w[1]:                       # the two smallest: lower the smallest
        target[0] = w[1] - gap * w[2]
    else:                                                # the two largest: lift the middle one
        target[1] = w[2] * (1 - gap)
    y = (x @ E) * np.sqrt(target / w)
    return (y @ E.T + pts_Nx3.mean(0)).astype(np.float32)


def test_shipped_weights_are_equivariant_where_the_pca_frame_is_fragile(shipped):
    """4 stored samples with every part squeezed so that two eigenvalues of its covariance
    differ by 1e-2 of the largest, and the same 4 at 3e-3: the same contract, with the
    tolerance that the frame's conditioning allows (a greedy assembly's final poses on 2 of
    the 4 at each gap)."""
    name, params, config, s = shipped
    targets = np.repeat([1e-2, 3e-3], 4)
    pts = np.concatenate([s["points"][:4]] * 2)
    mask = np.concatenate([s["mask"][:4]] * 2)
    for b, p in np.argwhere(mask):
        pts[b, p] = _squeeze_to_gap(pts[b, p], targets[b])
    chex.assert_trees_all_close(_relative_gap(pts)[mask], np.broadcast_to(targets[:, None], mask.shape)[mask],
                                rtol=1e-3)
    # the greedy assembly's final poses (see above) on the first 2 samples at each gap
    final = np.isin(np.arange(8) % 4, [0, 1]) if config.model.refine_greedy else slice(None)
    _check(name, "gaps 1e-2 and 3e-3", params, config, pts, mask, seed=1, final=final)


def test_the_frame_free_baseline_breaks_the_contract():
    """The shipped mating weights with ``model.frame="none"`` (the same network once on the
    raw coordinates): the check above must fail on it, so it can fail."""
    name = "mating"
    params, config = ja.load_checkpoint(name)
    s = np.load(os.path.join(os.path.dirname(pretrained_path(name)), "samples.npz"))
    cfg = dataclasses.replace(config, model=dataclasses.replace(config.model, frame="none"))
    pts, mask = s["points"][:4], s["mask"][:4]
    Q, moved = _move_every_part(pts, 0)
    rot, pt, _, _ = _errors(params, cfg, pts, mask, Q, moved)
    m = np.asarray(mask, bool)
    assert np.median(rot[m]) > 0.1, np.median(rot[m])
    with pytest.raises(AssertionError, match="pose error"):
        _check(name, "frame none", params, cfg, pts, mask, seed=0)
