"""Model-level properties: correlation equivariance, assembly invariances, padding, API."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import gaussian_parts, grow_part, move_part
from jax_assembly.testing import float32_atol as reorder_atol

import jax_assembly as ja
from jax_assembly import geometry as g
from jax_assembly import graph, presets, vn
from jax_assembly.config import ModelConfig
from jax_assembly.model import correlate, dense_G, encoder as E, forward

TINY = ModelConfig(k=6, edge_channels=4, feat_dim=8, regressor_widths=(32, 16), head_hidden=16,
                   vn_head_channels=(8, 4), recon_points=16, recon_widths=(16,), disc_widths=(8, 16), disc_points=32)
N = 48
DEPTH = 10  # layers of the tiny network, encoder and head, that a reordered sum passes through


def scale_of(x) -> float:
    """A quantity's size for its tolerance: its largest entry (at least 1e-3, so a quantity that
    is all near zero is not held to a tolerance below its own rounding noise)."""
    return max(1e-3, float(jnp.max(jnp.abs(jnp.asarray(x)))))


def _close(got, want, width=N, what=""):
    """``got == want`` up to the rounding of a reordered float32 computation of their size."""
    atol = reorder_atol(scale_of(want), depth=DEPTH, width=width)
    chex.assert_trees_all_close(jnp.asarray(got), jnp.asarray(want), rtol=0.0, atol=atol, custom_message=what)


def _assert_same_poses(got, want, what):
    """Two float32 evaluations of the same poses (rot, trans) in another summation order: equal to
    the worst-case accumulated rounding of their size (``float32_atol``: depth x width roundings,
    not one machine's output); the widest sum is the mean over the N points of a part."""
    for key in ("rot", "trans"):
        atol = reorder_atol(scale_of(want[key]), depth=DEPTH, width=N)
        chex.assert_trees_all_close(got[key], want[key], rtol=0.0, atol=atol, custom_message=f"{what}: {key}")


def _parts(seed, B=2, P=3):
    return gaussian_parts(seed, B, P, N)


def _rot(seed):
    return g.random_rotation(jax.random.PRNGKey(1000 + seed))




@pytest.fixture(scope="module", params=["mlp", "vn"])
def setup(request):
    cfg = dataclasses.replace(TINY, rot_head=request.param)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    fwd = jax.jit(lambda pts, m: forward(params, pts, m, cfg))
    return cfg, params, fwd


@pytest.fixture(scope="module")
def h_setup():
    """H is computed before any pose head, so one head is enough for its tests."""
    params = ja.init_params(jax.random.PRNGKey(0), TINY)
    return TINY, params, jax.jit(lambda pts, m: forward(params, pts, m, TINY))


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-12))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_H_equivariant_to_own_rotation_invariant_to_others(h_setup, seed):
    cfg, params, fwd = h_setup
    pts = _parts(seed)
    mask = jnp.ones(pts.shape[:2], bool)
    H = fwd(pts, mask)["H"]
    Q = _rot(seed)
    H_i = fwd(move_part(pts, 0, 1, Q), mask)["H"]
    # part 1 rotated: its H rotates (H @ Q.T), the others' H are unchanged
    assert _rel(H_i[0, 1], H[0, 1] @ Q.T) <= reorder_atol(depth=DEPTH, width=N)
    tol = reorder_atol(depth=DEPTH, width=N)  # relative: _rel divides by the size
    assert _rel(H_i[0, 0], H[0, 0]) <= tol and _rel(H_i[0, 2], H[0, 2]) <= tol
    assert _rel(H_i[1], H[1]) <= tol  # other objects untouched


def test_residual_correlation_keeps_the_part_and_its_symmetries():
    """``corr_residual``: H_i = F_i + (the paper's correlation), equivariant to part i's own
    rotation, invariant to the other parts' rotations."""
    from jax_assembly.model.correlation import correlate
    cfg = dataclasses.replace(TINY, corr_residual=True)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    fwd = jax.jit(lambda pts, m: forward(params, pts, m, cfg))
    pts = _parts(3)
    mask = jnp.ones(pts.shape[:2], bool)
    out = fwd(pts, mask)
    want = out["F"] + correlate(params["gen"]["g_proj"], out["F"], out["inv"], mask)
    _close(out["H"], want, what="H = F + correlation")
    assert _rel(out["H"], out["F"]) > 1e-2  # the correlation term is there
    Q = _rot(7)
    H_i = fwd(move_part(pts, 0, 2, Q), mask)["H"]
    assert _rel(H_i[0, 2], out["H"][0, 2] @ Q.T) <= reorder_atol(depth=DEPTH, width=N)
    tol = reorder_atol(depth=DEPTH, width=N)
    assert _rel(H_i[0, 0], out["H"][0, 0]) <= tol and _rel(H_i[0, 1], out["H"][0, 1]) <= tol
    # without the correlation there is nothing to add: an error, not a silent no-op
    with pytest.raises(ValueError, match="corr_residual"):
        ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(cfg, corr=False))


def _assembled_pts(out, pts):
    return jnp.einsum("bpij,bpnj->bpni", out["rot"], pts) + out["trans"][:, :, None]


@pytest.mark.parametrize("seed", [0, 1])
def test_assembly_invariances(setup, seed):
    cfg, params, fwd = setup
    pts = _parts(seed)
    mask = jnp.ones(pts.shape[:2], bool)
    ref = _assembled_pts(fwd(pts, mask), pts)
    Q = _rot(seed)
    shift = jnp.array([0.3, -0.5, 0.2])
    # rotate + translate another part (part 2): part 0's assembled points do not move
    moved = move_part(pts, 0, 2, Q, shift)
    out = _assembled_pts(fwd(moved, mask), moved)
    np.testing.assert_allclose(np.asarray(out[0, 0]), np.asarray(ref[0, 0]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(out[0, 1]), np.asarray(ref[0, 1]), atol=1e-4)
    # translate part 0 itself: unchanged
    moved = pts.at[0, 0].add(shift)
    out = _assembled_pts(fwd(moved, mask), moved)
    np.testing.assert_allclose(np.asarray(out[0, 0]), np.asarray(ref[0, 0]), atol=1e-4)
    # rotate part 0 itself: invariant only with the equivariant head
    moved = move_part(pts, 0, 0, Q)
    out = _assembled_pts(fwd(moved, mask), moved)
    err = float(jnp.max(jnp.abs(out[0, 0] - ref[0, 0])))
    if cfg.rot_head == "vn":
        assert err <= 1e-4
    else:
        assert err > 1e-3  # the paper's MLP head is not equivariant; this shows the test can fail


def test_permuting_parts_permutes_outputs(setup):
    cfg, params, fwd = setup
    pts = _parts(3, B=1, P=4)
    mask = jnp.ones((1, 4), bool)
    out = fwd(pts, mask)
    perm = jnp.array([2, 0, 3, 1])
    outp = fwd(pts[:, perm], mask)
    chex.assert_shape([outp["rot"], outp["trans"]], [(1, 4, 3, 3), (1, 4, 3)])
    _assert_same_poses(outp, {k: out[k][:, perm] for k in ("rot", "trans")}, "permuted parts")


def test_padded_parts_change_nothing(setup):
    cfg, params, fwd = setup
    pts = _parts(4, B=1, P=3)
    out = fwd(pts, jnp.ones((1, 3), bool))
    padded = jnp.concatenate([pts, jnp.zeros((1, 2, N, 3))], axis=1)
    # garbage in a padded slot must not matter either
    padded2 = padded.at[0, 4].set(jax.random.normal(jax.random.PRNGKey(9), (N, 3)) * 5)
    mask = jnp.array([[True, True, True, False, False]])
    for pp in (padded, padded2):
        outp = fwd(pp, mask)
        _assert_same_poses({k: outp[k][:, :3] for k in ("rot", "trans")}, out, "padded object")
        # padded slots get exactly the identity pose (a select, no arithmetic)
        chex.assert_trees_all_equal(outp["rot"][:, 3:], jnp.broadcast_to(jnp.eye(3), (1, 2, 3, 3)))
        chex.assert_trees_all_equal(outp["trans"][:, 3:], jnp.zeros((1, 2, 3)))


def test_one_part_object_falls_back_to_its_own_correlation(setup):
    """A one-part object has no other parts: H_0 = G_0 F_0 (the dense form), its pose is a
    proper rotation, and it equals the pose the part gets alone in a batch of its own."""
    cfg, params, fwd = setup
    pts = _parts(5, B=1, P=3)
    out = fwd(pts, jnp.array([[True, False, False]]))
    for key in ("rot", "trans", "H"):
        assert np.all(np.isfinite(np.asarray(out[key])))
    G = dense_G(params["gen"]["g_proj"], out["inv"])[0, 0]               # f x f
    _close(out["H"][0, 0], G @ out["F"][0, 0], width=cfg.f, what="H_0 = G_0 F_0")
    R = np.asarray(out["rot"][0, 0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert abs(np.linalg.det(R) - 1.0) < 1e-5
    alone = fwd(pts[:, :1], jnp.array([[True]]))
    np.testing.assert_allclose(np.asarray(alone["rot"][0, 0]), R, atol=2e-4)  # float32, other batch shape


def test_correlation_factored_equals_dense():
    key = jax.random.PRNGKey(0)
    f, B, P = 10, 2, 4
    F = jax.random.normal(key, (B, P, f, 3))
    inv = jax.random.normal(jax.random.fold_in(key, 1), (B, P, f, 3))
    mask = jnp.array([[True, True, True, False], [True, True, False, False]])
    from jax_assembly.model.correlation import g_proj_init
    gp = g_proj_init(jax.random.fold_in(key, 2), f)
    H = correlate(gp, F, inv, mask)
    G = dense_G(gp, inv)  # B x P x f x f
    for b in range(B):
        valid = [p for p in range(P) if mask[b, p]]
        for i in valid:
            ref = sum(G[b, j] @ F[b, i] for j in valid if j != i) / (len(valid) - 1)
            _close(H[b, i], ref, width=f * P, what="factored vs dense")
    # G really is Linear(3 -> f) applied to the invariant rows
    _close(G[0, 0], inv[0, 0] @ gp["w"].T + gp["b"], width=3, what="G = Linear(3 -> f)")


def _reference_vn_encoder(params, pts, cfg):
    """The straightforward formulation: trailing-3 layout, explicit edge features, linear after gather."""
    k, mode = cfg.k, cfg.norm
    x0 = pts[:, None, :]
    e = graph.edge_features(x0, graph.knn(pts, k))
    x1 = jnp.mean(vn.block_apply(params["conv2"], vn.block_apply(params["conv1"], e, mode), mode), axis=1)
    e = graph.edge_features(x1, graph.knn_vectors(x1, k))
    x2 = jnp.mean(vn.block_apply(params["conv4"], vn.block_apply(params["conv3"], e, mode), mode), axis=1)
    e = graph.edge_features(x2, graph.knn_vectors(x2, k))
    x3 = jnp.mean(vn.block_apply(params["conv5"], e, mode), axis=1)
    x = vn.block_apply(params["conv6"], jnp.concatenate([x1, x2, x3], axis=1), mode)
    xm = jnp.concatenate([x, jnp.broadcast_to(jnp.mean(x, 0), x.shape)], axis=1)
    F = jnp.mean(xm, axis=0)
    inv, _ = vn.std_feature_apply(params["std"], F, cfg.head_norm)
    return F, inv


@pytest.mark.parametrize("cfg", [TINY, ModelConfig()], ids=["tiny", "default"])
def test_fast_encoder_equals_reference(cfg):
    params = E.vn_encoder_init(jax.random.PRNGKey(1), cfg)
    n = 64 if cfg is TINY else 256
    pts = jax.random.normal(jax.random.PRNGKey(2), (n, 3)) * jnp.array([1.0, 0.7, 0.4])
    F, inv = jax.jit(lambda p: E.vn_encoder_apply(params, p, cfg))(pts)
    Fr, invr = jax.jit(lambda p: _reference_vn_encoder(params, p, cfg))(pts)
    assert F.shape == (cfg.f, 3) and inv.shape == (cfg.f, 3)
    width = max(n, cfg.feat_dim)  # the widest sum: over the points, or over the channels
    _close(F, Fr, width, "F")
    _close(inv, invr, width, "inv")


def test_encoder_equivariance_and_invariance():
    params = E.vn_encoder_init(jax.random.PRNGKey(3), TINY)
    pts = _parts(6)[0, 0]
    pts = pts - pts.mean(0)
    enc = jax.jit(lambda p: E.vn_encoder_apply(params, p, TINY))
    F, inv = enc(pts)
    for s in range(3):
        Q = _rot(10 + s)
        Fq, invq = enc(pts @ Q.T)
        assert _rel(Fq, F @ Q.T) <= reorder_atol(depth=DEPTH, width=N)
        assert _rel(invq, inv) <= reorder_atol(depth=DEPTH, width=N)


def test_assemble_api_shapes_jit_vmap():
    cfg = TINY
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = _parts(7, B=2, P=3)
    mask = jnp.array([[True, True, True], [True, True, False]])
    R, t = ja.assemble(params, pts, mask, cfg)
    assert R.shape == (2, 3, 3, 3) and t.shape == (2, 3, 3)
    assert R.dtype == jnp.float32 and t.dtype == jnp.float32
    # also accepts the full Config, and numpy inputs
    R2, _ = ja.assemble(params, np.asarray(pts), np.asarray(mask), ja.Config(model=cfg))
    _close(R2, R, what="Config and numpy inputs")
    # inside the caller's jit with a static config
    Rj, tj = jax.jit(ja.assemble, static_argnames="config")(params, pts, mask, config=cfg)
    _close(Rj, R, what="inside jit")
    # vmapped over a batch of unbatched objects
    Rv, tv = jax.vmap(lambda p, m: ja.assemble(params, p, m, cfg))(pts, mask)
    _close(Rv, R, what="vmapped rot")
    _close(tv, t, what="vmapped trans")
    # the contract: rot @ x + trans
    ref = jnp.einsum("bpij,bpnj->bpni", R, pts) + t[:, :, None]
    out = forward(params, pts, mask, cfg)
    _close(_assembled_pts(out, pts), ref, what="rot @ x + trans")


def test_assemble_rejects_bad_shapes():
    params = ja.init_params(jax.random.PRNGKey(0), TINY)
    with pytest.raises(ValueError, match=r"parts must be \[B, P, N, 3\]"):
        ja.assemble(params, jnp.zeros((2, 3, N, 2)), jnp.ones((2, 3), bool), TINY)
    with pytest.raises(ValueError, match="mask must be"):
        ja.assemble(params, jnp.zeros((2, 3, N, 3)), jnp.ones((2, 4), bool), TINY)


def test_baseline_encoder_runs_and_is_not_equivariant():
    cfg = dataclasses.replace(TINY, encoder="dgcnn", dgcnn_channels=8)
    params = E.dgcnn_encoder_init(jax.random.PRNGKey(0), cfg)
    pts = _parts(8)[0, 0]
    pts = pts - pts.mean(0)
    F, inv = E.dgcnn_encoder_apply(params, pts, cfg)
    Q = _rot(3)
    Fq, _ = E.dgcnn_encoder_apply(params, pts @ Q.T, cfg)
    assert F.shape == (cfg.f, 3)
    assert _rel(Fq, F @ Q.T) > 1e-2
    full = ja.init_params(jax.random.PRNGKey(0), cfg)
    R, t = ja.assemble(full, _parts(8), jnp.ones((2, 3), bool), cfg)
    assert np.all(np.isfinite(np.asarray(R)))


def test_default_parameter_count_by_hand():
    # the paper's network at the release's widths (~3.1M, as the reference), layer by layer
    c, feat, f = 21, 512, 1024                               # edge_channels, feat_dim, 2 * feat_dim
    block = lambda i, o, share=False: o * i + (1 if share else o) * i + 2 * o  # linear, directions, norm
    encoder = (block(2, c) + block(c, c) + block(2 * c, c) + block(c, c) + block(2 * c, c)
               + block(3 * c, feat, share=True)
               + block(f, f // 2) + block(f // 2, f // 4) + 3 * (f // 4))      # std-feature frame head
    dense = lambda i, o: i * o + o
    head = (dense(3 * f, 512) + 2 * 512 + dense(512, 256) + 2 * 256           # trunk with LayerNorms
            + dense(256, 128) + 2 * 128 + dense(128, 6)                       # 6D rotation
            + dense(256, 128) + 2 * 128 + dense(128, 3))                      # translation
    cfg = dataclasses.replace(ModelConfig(), recon=False, adv=False)
    p = ja.init_params(jax.random.PRNGKey(0), cfg)["gen"]
    assert ja.model.count_params(p["encoder"]) == encoder
    assert ja.model.count_params(p["g_proj"]) == 3 * f + f
    assert ja.model.count_params(p["head"]) == head
    assert ja.model.count_params(p) == encoder + 4 * f + head == 3129754


def test_recipe_parameter_count_by_hand():
    # the CPU recipe's inference network, counted layer by layer from its definition
    c, w, f = 32, 128, 128                                   # fa_channels, fa_width, 2 * feat_dim
    pooled = 2 * w + 1                                       # max + mean pooled features + log scale
    edge = lambda i, o: i * o + (i * o + o) + 2 * o          # neighbour map, centre map + bias, LayerNorm
    encoder = edge(3, c) + edge(c, c) + ((3 + 2 * c) * w + 2 * w) + 2 * (pooled * 3 * f + 3 * f) + (pooled + 1)
    vn_block = lambda i, o: 2 * i * o + 2 * o                # linear, direction map, norm gamma/beta
    head = vn_block(f, 64) + vn_block(64, 32) + 3 * 32 + 32  # two blocks, 3 rotation vectors, u
    p = ja.init_params(jax.random.PRNGKey(0), presets.RECIPE_MODEL)
    assert set(p["gen"]) == {"encoder", "head"} and p["disc"] == {}  # no correlation, no G projection
    assert ja.model.count_params(p["gen"]["encoder"]) == encoder == 209666
    assert ja.model.count_params(p["gen"]["head"]) == head
    assert ja.model.count_params(p) == encoder + head == 230466
    # with the paper's correlation switched back on, its G projection Linear(3 -> f) is added
    with_corr = ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(presets.RECIPE_MODEL, corr=True))
    assert ja.model.count_params(with_corr["gen"]["g_proj"]) == 3 * f + f
    assert ja.model.count_params(with_corr) == 230466 + 4 * f


def test_unknown_compiler_option_is_dropped(monkeypatch):
    from jax_assembly import _jit
    monkeypatch.setattr(_jit, "_CPU_OPTIONS", {"xla_cpu_no_such_option_for_this_test": "1"})
    _jit._probe.cache_clear()
    try:
        assert _jit.compiler_options() is None
        f = _jit.jit(lambda x: x * 3)
        np.testing.assert_allclose(np.asarray(f(jnp.ones(3))), 3.0)
    finally:
        _jit._probe.cache_clear()


def test_cpu_compiler_options_probe_and_nested_use():
    from jax_assembly._jit import compiler_options, jit
    opts = compiler_options()
    if jax.default_backend() == "cpu":  # jax >= 0.10's XLA:CPU knows the option
        assert opts == {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
    f = jit(lambda x: jnp.sin(x) * 2)
    x = jnp.linspace(0, 1, 5)
    np.testing.assert_allclose(np.asarray(f(x)), np.sin(np.asarray(x)) * 2, rtol=1e-6)
    # nested inside the caller's jit and vmap the options are left to the outer jit
    np.testing.assert_allclose(np.asarray(jax.jit(f)(x)), np.asarray(f(x)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(x)), np.asarray(f(x)), rtol=1e-6)


@pytest.mark.parametrize("n_vectors", [2, 3])
@pytest.mark.parametrize("trans", ["invariant", "vector", "canonical"])
def test_vn_head_alone_is_equivariant(n_vectors, trans):
    """The VN pose head on its own: R(H Q^T) = R(H) Q^T and t(H Q^T) = t(H)."""
    from jax_assembly.model import heads
    params = heads.vn_head_init(jax.random.PRNGKey(4), 16, (8, 4), 16, n_vectors, trans)
    apply = jax.jit(lambda h: heads.vn_head_apply(params, h, 16))
    H = jax.random.normal(jax.random.PRNGKey(5), (16, 3))
    R, t = apply(H)
    np.testing.assert_allclose(np.asarray(R @ R.T), np.eye(3), atol=1e-5)
    assert abs(float(jnp.linalg.det(R)) - 1.0) < 1e-5
    for s in range(3):
        Q = _rot(20 + s)
        Rq, tq = apply(H @ Q.T)
        assert _rel(Rq, R @ Q.T) <= 1e-4
        assert _rel(tq, t) <= 1e-4



def test_mlp_head_reads_the_rotation_rows():
    """The MLP head's two predicted vectors are the rotation's first two rows, by hand:
    row 0 the first vector normalised, row 1 the second with its row-0 part removed, row 2
    their cross product (the release's convention; reading the columns fails this test)."""
    from jax_assembly.model.heads import MLPPoseHead
    head = MLPPoseHead((16, 8), 8)
    H = jax.random.normal(jax.random.PRNGKey(6), (12, 3))
    params = head.init(jax.random.PRNGKey(7), H)["params"]
    (R, _), state = head.apply({"params": params}, H, capture_intermediates=True)
    r6 = np.asarray(state["intermediates"]["rot"]["__call__"][0], np.float64)
    a1, a2 = r6[:3], r6[3:]
    b1 = a1 / np.linalg.norm(a1)
    b2 = a2 - (b1 @ a2) * b1
    b2 /= np.linalg.norm(b2)
    np.testing.assert_allclose(np.asarray(R), np.stack([b1, b2, np.cross(b1, b2)]), atol=1e-5)
    assert not np.allclose(np.asarray(R), np.stack([b1, b2, np.cross(b1, b2)]).T, atol=1e-3)

@pytest.mark.parametrize("encoder", ["vn", "fa"])
def test_whole_shape_feature_is_equivariant_and_matches_encode_whole(encoder):
    from jax_assembly.model import encode_whole
    cfg = dataclasses.replace(TINY, encoder=encoder, fa_channels=8, fa_width=16)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = _parts(8)
    mask = jnp.ones(pts.shape[:2], bool)
    whole = pts.reshape(pts.shape[0], -1, 3)[:, ::3]  # N points of the whole
    fwd = jax.jit(lambda p, w: forward(params, p, mask, cfg, whole_BxNx3=w)["F_whole"])
    Fw = fwd(pts, whole)
    assert _rel(Fw, encode_whole(params, whole, cfg)) <= reorder_atol(depth=DEPTH, width=N)
    Q = _rot(30)
    assert _rel(fwd(pts, whole @ Q.T + 0.3), Fw @ Q.T) <= 1e-4  # rotated and moved whole


def test_reconstruction_is_invariant_to_the_part_pose():
    from jax_assembly.model import decode
    cfg = dataclasses.replace(TINY, recon=True)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = _parts(9)
    mask = jnp.ones(pts.shape[:2], bool)
    rec = jax.jit(lambda p: decode(params, forward(params, p, mask, cfg)["inv"], cfg))
    base = rec(pts)
    moved = rec(move_part(pts, 0, 2, _rot(40), shift=jnp.array([0.5, -0.2, 0.1])))
    assert base.shape == (2, 3, cfg.recon_points, 3)
    assert _rel(moved, base) <= 1e-4
    assert _rel(moved[0, 2], base[0, 2] @ _rot(40).T) > 1e-2  # not trivially constant in the pose


@pytest.mark.parametrize("model", ["paper", "recipe"])
def test_equivariance_at_the_default_widths(model):
    """The shipped architectures at their real widths (few points, to stay fast): the
    rotated part's pose follows its rotation, the other parts' poses do not move."""
    from jax_assembly import presets
    cfg = presets.PAPER_MODEL if model == "paper" else presets.RECIPE_MODEL
    cfg = dataclasses.replace(cfg, rot_head="vn_svd", head_trans="vector", recon=False, adv=False, te=False)
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    key = jax.random.PRNGKey(11)
    pts = jax.random.normal(key, (1, 2, 32, 3)) * jnp.array([0.2, 0.12, 0.06])
    pts = pts + 0.3 * jax.random.normal(jax.random.fold_in(key, 1), (1, 2, 1, 3))
    mask = jnp.ones((1, 2), bool)
    fwd = jax.jit(lambda p: forward(params, p, mask, cfg))
    out = fwd(pts)
    Q = _rot(50)
    out_q = fwd(move_part(pts, 0, 1, Q))
    assert _rel(out_q["rot"][0, 1], out["rot"][0, 1] @ Q.T) <= 1e-3
    assert _rel(out_q["rot"][0, 0], out["rot"][0, 0]) <= 1e-3
    assert _rel(_assembled_pts(out_q, move_part(pts, 0, 1, Q)), _assembled_pts(out, pts)) <= 1e-3


@pytest.mark.parametrize("encoder", ["fa"])
def test_gradients_are_finite_with_padded_parts(encoder):
    """Padded slots hold zeros; with the SVD head (and the frame-averaged encoder) their
    gradients were NaN (SVD of a zero matrix) and the recipe's first fracture step aborted.
    The network now sees a placeholder part there, and the valid parts' outputs are as
    before."""
    from jax_assembly.train import objective
    cfg = ja.Config(model=dataclasses.replace(TINY, encoder=encoder, fa_channels=8, fa_width=16, rot_head="vn_svd",
                                              head_trans="vector", recon=False, adv=False, te=False))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = _parts(12, B=2, P=3)
    mask = jnp.array([[True, True, False], [True, False, False]])
    pts = jnp.where(mask[..., None, None], pts, 0.0)  # padded slots are zeros, as the loader pads
    batch = {"points": pts, "mask": mask, "rot": jnp.broadcast_to(_rot(60), (2, 3, 3, 3)),
             "trans": jnp.zeros((2, 3, 3))}
    grads = jax.jit(jax.grad(lambda p: objective.generator_loss(p, batch, jax.random.PRNGKey(1), cfg)[0]))(params)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grads))
    # the valid parts do not see what fills the padded slots
    fwd = jax.jit(lambda x: forward(params, x, mask, cfg))
    out = fwd(pts)
    out2 = fwd(jnp.where(mask[..., None, None], pts, 7.0))
    _close(out2["rot"], out["rot"], what="padded slots filled with 7")


# ----------------------------------------------------------------------------- frame averaging
FA = dataclasses.replace(TINY, encoder="fa", fa_channels=8, fa_width=16, corr=False, rot_head="vn_svd",
                         head_trans="vector", recon=False, adv=False, te=False)


def _reference_fa_branches(enc, pts, cfg):
    """The frame-averaged network written one branch at a time, with the plain gather-then-max."""
    frames, scale = E._frames(cfg, pts)
    idx = graph.knn(pts, cfg.k)

    def edge(p, h):
        hj_minus_hi = graph.gather_neighbors(h, idx) - h[:, None]
        y = hj_minus_hi @ p["nbr"]["w"] + (h @ p["ctr"]["w"] + p["ctr"]["b"])[:, None]
        return E._layer_norm(jnp.max(jax.nn.leaky_relu(y, 0.2), axis=1), p["ln"])

    def branch(frame):
        X = pts @ frame / scale
        h1 = edge(enc["edge1"], X)
        h2 = edge(enc["edge2"], h1)
        h = jax.nn.leaky_relu(E._layer_norm(jnp.concatenate([X, h1, h2], -1) @ enc["point"]["w"], enc["point"]), 0.2)
        g_ = jnp.concatenate([jnp.max(h, 0), jnp.mean(h, 0), jnp.log(scale)[None]])
        F = (g_ @ enc["to_F"]["w"] + enc["to_F"]["b"]).reshape(cfg.f, 3) @ frame.T * scale
        return F, (g_ @ enc["to_inv"]["w"] + enc["to_inv"]["b"]).reshape(cfg.f, 3), g_ @ enc["score"]["w"][:, 0]
    F, inv, score = zip(*[branch(fr) for fr in frames])
    return jnp.stack(F), jnp.stack(inv), jnp.stack(score) + enc["score"]["b"][0]


def test_frame_averaged_branches_equal_the_one_branch_at_a_time_reference():
    # the encoder runs the four branches side by side in each point's row (one gather per layer)
    cfg = dataclasses.replace(FA, k=5)
    enc = E.fa_encoder_init(jax.random.PRNGKey(5), cfg)
    pts = jax.random.normal(jax.random.PRNGKey(6), (48, 3)) * jnp.array([0.3, 0.2, 0.1])
    pts = pts - pts.mean(0)
    got = E.fa_encoder_branches(enc, pts, cfg)[:3]
    want = _reference_fa_branches(enc, pts, cfg)
    for a, b, what in zip(got, want, ("F_d", "inv_d", "score_d")):
        _close(a, b, width=cfg.fa_width * 2 + 1, what=what)
    assert float(jnp.std(want[2])) > 0  # the branches differ


def _d2_symmetric_part(seed, n=16):
    """A centred anisotropic cloud that the three half turns about its axes map onto itself
    (``4 n`` points), turned by a random rotation: what a box or a cylinder looks like."""
    x = jax.random.normal(jax.random.PRNGKey(seed), (n, 3)) * jnp.array([0.3, 0.15, 0.07])
    flips = jnp.asarray(g.SIGN_FLIPS)
    pts = (x[None] * flips[:, None]).reshape(-1, 3)
    return pts @ _rot(seed).T


def test_frame_averaging_cancels_on_a_part_its_sign_flips_map_onto_itself():
    """The averaged encoder's ``F`` of an exactly D2-symmetric part is zero (its four branches
    agree and the flips sum to zero), so no pose can be read from it. (Posing each branch as a
    hypothesis instead, ``model.fa_branches="hypotheses"``, lived until commit c93e1e6:
    docs/research/symmetry.md.)"""
    pts = _d2_symmetric_part(3)
    params = ja.init_params(jax.random.PRNGKey(0), FA)
    F, _ = E.fa_encoder_apply(params["gen"]["encoder"], pts, FA)
    F_d = E.fa_encoder_branches(params["gen"]["encoder"], pts, FA)[0]
    assert float(jnp.linalg.norm(F)) <= 1e-4 * float(jnp.linalg.norm(F_d[0]))


def test_a_part_is_posed_from_its_own_shape_alone():
    """No stage before the geometric solve reads the other parts (the frame-averaged recipe, no
    correlation): part 0 does not move when part 2 grows."""
    params = ja.init_params(jax.random.PRNGKey(0), FA)
    fwd = jax.jit(lambda pts: forward(params, pts, jnp.ones((2, 3), bool), FA))
    pts = _parts(3)
    out, out_b = fwd(pts), fwd(grow_part(pts, 2, 1.8))
    _close(out_b["rot"][:, :2], out["rot"][:, :2], what="the other parts' rotations")


@pytest.mark.parametrize("cfg", [FA, dataclasses.replace(FA, contact_head=True)], ids=["fa", "contact"])
def test_chunked_encoding_gives_the_same_poses(cfg):
    """``model.encoder_chunk`` (parts encoded a few at a time, rematerialised) changes memory,
    not results: 6 parts in chunks of 4 (one padded chunk) pose as in one call (and give the
    same contact logits)."""
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    pts = _parts(31)
    mask = jnp.array([[True, True, True], [True, True, False]])
    out = forward(params, pts, mask, cfg)
    out_c = forward(params, pts, mask, dataclasses.replace(cfg, encoder_chunk=4))
    for k in ("rot", "trans") + (("contact_logits",) if cfg.contact_head else ()):
        _close(out_c[k], out[k], what=k)
