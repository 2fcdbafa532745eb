"""``model.part_context``: the parts of an object see each other through invariant attention.

Properties: every part moved by its own uniformly random rotation and shift leaves the assembly
unchanged; a part's pose depends on the other parts' shapes (not on their order, their poses or
a padded slot's content); at initialisation the model is the one without the context; the
attention against a numpy loop written from the formula.
"""
import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import gaussian_parts, grow_part, move_part

import jax_assembly as ja
from jax_assembly import geometry as g
from jax_assembly.config import ModelConfig
from jax_assembly.model import context, forward
from jax_assembly.testing import float32_atol

N = 48
BASE = ModelConfig(encoder="fa", k=6, feat_dim=8, fa_channels=8, fa_width=16, corr=False, rot_head="vn_svd",
                   head_trans="vector", vn_head_channels=(8, 4), head_hidden=16, recon=False, adv=False, te=False)
CTX = dataclasses.replace(BASE, part_context=16, part_context_heads=2)
TOL = float32_atol(1.0, depth=12, width=N)  # poses of size 1 through ~12 layers with sums over N points


def _parts(seed, B=2, P=3):
    return gaussian_parts(seed, B, P, N)


def _assembled(out, pts):
    return jnp.einsum("bpij,bpnj->bpni", out["rot"], pts) + out["trans"][:, :, None]


@pytest.fixture(scope="module")
def live():
    """Tiny context model whose scale-and-shift weights are random (they start at zero), so that
    the context actually changes the poses."""
    params = ja.init_params(jax.random.PRNGKey(0), CTX)
    film = params["gen"]["context"]["film"]
    assert not np.any(np.asarray(film["w"])) and not np.any(np.asarray(film["b"]))
    params["gen"]["context"]["film"] = {k: 0.5 * jax.random.normal(jax.random.PRNGKey(5 + i), v.shape)
                                        for i, (k, v) in enumerate(film.items())}
    fwd = jax.jit(lambda pts, m: forward(params, pts, m, CTX))
    return params, fwd


@pytest.mark.parametrize("seed", [0, 1])
def test_every_part_moved_on_its_own_leaves_the_assembly(live, seed):
    params, fwd = live
    pts = _parts(seed)
    mask = jnp.array([[True, True, True], [True, True, False]])
    out = fwd(pts, mask)
    moved = pts
    for b in range(2):
        for p in range(3):
            Q = g.random_rotation(jax.random.PRNGKey(100 * seed + 3 * b + p))
            shift = 0.4 * jax.random.normal(jax.random.PRNGKey(200 * seed + 3 * b + p), (3,))
            moved = move_part(moved, b, p, Q, shift)
            if (b, p) == (0, 1):
                Q01 = Q
    out_m = fwd(moved, mask)
    m = np.asarray(mask)
    chex.assert_trees_all_close(_assembled(out_m, moved)[m], _assembled(out, pts)[m], atol=3 * TOL, rtol=0)
    chex.assert_trees_all_close(out_m["rot"][0, 1], out["rot"][0, 1] @ Q01.T, atol=TOL, rtol=0)


def test_a_part_reads_the_other_parts_shapes_not_their_order_or_padding(live):
    params, fwd = live
    pts = _parts(3)
    mask = jnp.array([[True, True, True], [True, True, False]])
    out = fwd(pts, mask)
    bigger = grow_part(pts, 2, 1.8)
    out_b = fwd(bigger, mask)
    # part 2 of object 0 is real: parts 0 and 1 change, rotation and translation
    assert float(jnp.max(jnp.abs(out_b["rot"][0, :2] - out["rot"][0, :2]))) > 1e-2
    assert float(jnp.max(jnp.abs(out_b["trans"][0, :2] - out["trans"][0, :2]))) > 1e-3
    # part 2 of object 1 is a padded slot: nothing changes
    chex.assert_trees_all_close(out_b["rot"][1, :2], out["rot"][1, :2], atol=TOL, rtol=0)
    chex.assert_trees_all_close(out_b["trans"][1, :2], out["trans"][1, :2], atol=TOL, rtol=0)
    # the order of the other parts does not matter; the outputs permute with the parts
    full = jnp.ones((2, 3), bool)
    ref = fwd(pts, full)
    perm = jnp.array([2, 0, 1])
    out_p = fwd(pts[:, perm], full)
    chex.assert_trees_all_close(out_p["rot"], ref["rot"][:, perm], atol=TOL, rtol=0)
    chex.assert_trees_all_close(out_p["trans"], ref["trans"][:, perm], atol=TOL, rtol=0)


def test_without_the_context_the_other_parts_do_not_matter():
    """The counterpart: the plain recipe's part 0 does not move when part 2 grows."""
    params = ja.init_params(jax.random.PRNGKey(0), BASE)
    fwd = jax.jit(lambda pts: forward(params, pts, jnp.ones((2, 3), bool), BASE))
    pts = _parts(3)
    out, out_b = fwd(pts), fwd(grow_part(pts, 2, 1.8))
    chex.assert_trees_all_close(out_b["rot"][:, :2], out["rot"][:, :2], atol=TOL, rtol=0)


def test_the_context_starts_as_the_model_without_it():
    """Zero scale and shift at initialisation: with the same encoder and head parameters the
    poses are those of the model without the context."""
    params = ja.init_params(jax.random.PRNGKey(1), CTX)
    plain = {"gen": {k: v for k, v in params["gen"].items() if k != "context"}, "disc": params["disc"]}
    pts = _parts(4)
    mask = jnp.array([[True, True, True], [True, False, False]])
    a, b = forward(params, pts, mask, CTX), forward(plain, pts, mask, BASE)
    chex.assert_trees_all_close(a["rot"], b["rot"], atol=TOL, rtol=0)
    chex.assert_trees_all_close(a["trans"], b["trans"], atol=TOL, rtol=0)


def test_one_part_and_padded_slots(live):
    """A part alone gets no message (its pose is that of the part alone in a batch of its own,
    finite); padded slots get the identity and their content does not matter."""
    params, fwd = live
    pts = _parts(6, B=1, P=3)
    out = fwd(pts, jnp.array([[True, False, False]]))
    assert np.all(np.isfinite(np.asarray(out["rot"]))) and np.all(np.isfinite(np.asarray(out["trans"])))
    alone = fwd(pts[:, :1], jnp.array([[True]]))
    chex.assert_trees_all_close(alone["rot"][0, 0], out["rot"][0, 0], atol=TOL, rtol=0)
    garbage = pts.at[0, 1].set(5.0 * jax.random.normal(jax.random.PRNGKey(2), (N, 3)))
    out_g = fwd(garbage, jnp.array([[True, False, False]]))
    chex.assert_trees_all_close(out_g["rot"][0, 0], out["rot"][0, 0], atol=TOL, rtol=0)
    chex.assert_trees_all_equal(out_g["rot"][0, 1:], jnp.broadcast_to(jnp.eye(3), (2, 3, 3)))


def _reference_context(p, s, mask, heads):
    """The module docstring's formula, one part and one head at a time, in float64 numpy."""
    P64 = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), p)
    lin = lambda q, x: x @ q["w"] + q["b"]
    ln = lambda x, q: (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5) * q["gamma"] + q["beta"]
    gelu = lambda x: 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))
    B, P, _ = s.shape
    out = np.zeros((B, P, P64["inp"]["w"].shape[1]))
    for b in range(B):
        x = ln(lin(P64["inp"], s[b]), P64["ln_in"])
        q, k, v = lin(P64["q"], x), lin(P64["k"], x), lin(P64["v"], x)
        C = x.shape[-1]
        d = C // heads
        for i in range(P):
            m = np.zeros(C)
            others = [j for j in range(P) if j != i and mask[b, j]]
            for h in range(heads):
                sl = slice(h * d, (h + 1) * d)
                if others:
                    logit = np.array([q[i, sl] @ k[j, sl] / math.sqrt(d) for j in others])
                    a = np.exp(logit - logit.max())
                    a /= a.sum()
                    m[sl] = sum(w * v[j, sl] for w, j in zip(a, others))
            z = x[i] + lin(P64["o"], m)
            out[b, i] = z + lin(P64["mlp2"], gelu(lin(P64["mlp1"], ln(z, P64["ln_mlp"]))))
    return out


def test_attention_matches_the_formula():
    p = context.context_init(jax.random.PRNGKey(0), 10, 8, 2)
    s = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (3, 4, 10)), np.float64)
    mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], bool)
    got = np.asarray(context.context_apply(p, jnp.asarray(s, jnp.float32), jnp.asarray(mask), 2))
    want = _reference_context(p, s, mask, 2)
    np.testing.assert_allclose(got[mask], want[mask], atol=1e-4, rtol=0)


def test_gradients_reach_the_context_and_are_finite_with_padding():
    from jax_assembly.train import objective
    cfg = ja.Config(model=CTX)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = _parts(12)
    mask = jnp.array([[True, True, False], [True, False, False]])
    pts = jnp.where(mask[..., None, None], pts, 0.0)
    batch = {"points": pts, "mask": mask, "rot": jnp.broadcast_to(g.random_rotation(jax.random.PRNGKey(3)), (2, 3, 3, 3)),
             "trans": jnp.zeros((2, 3, 3))}
    grads = jax.jit(jax.grad(lambda p: objective.generator_loss(p, batch, jax.random.PRNGKey(1), cfg)[0]))(params)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grads))
    # the zero-initialised scale and shift get a gradient (the context can start to learn)
    assert float(jnp.max(jnp.abs(grads["gen"]["context"]["film"]["w"]))) > 0


@pytest.mark.parametrize("change, match", [(dict(encoder="vn"), "encoder != 'fa'"), (dict(te=True), "te"),
                                           (dict(fa_branches="hypotheses"), "fa_branches"),
                                           (dict(part_context=10, part_context_heads=4), "multiple")])
def test_refuses_what_it_does_not_combine_with(change, match):
    with pytest.raises(ValueError, match=match):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(CTX, **change))


def test_assemble_contract_with_the_context(live):
    """jit-compiled ``assemble``: unbatched inputs, inside the caller's jit and vmap."""
    params, fwd = live
    pts = _parts(8)
    mask = jnp.array([[True, True, True], [True, True, False]])
    R, t = ja.assemble(params, pts, mask, CTX)
    out = fwd(pts, mask)
    chex.assert_trees_all_close(R, out["rot"], atol=TOL, rtol=0)
    R0, t0 = ja.assemble(params, pts[1], mask[1], CTX)
    chex.assert_trees_all_close(R0, R[1], atol=TOL, rtol=0)
    Rv, tv = jax.vmap(lambda p, m: ja.assemble(params, p, m, CTX))(pts, mask)
    chex.assert_trees_all_close(tv, t, atol=TOL, rtol=0)
