"""The object-pose stage (``model.object_pose``): the union of the posed parts posed as one, the
assembly moved rigidly by it, the assembly contract kept, and joining two checkpoints."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import bar_samples

import jax_assembly as ja
from jax_assembly import geometry as g
from jax_assembly.config import Config, DataConfig, ModelConfig
from jax_assembly.model import forward, object_stage_config
from jax_assembly.train import attach_object_pose, load_checkpoint, save_params

BASE = ModelConfig(encoder="fa", k=6, feat_dim=8, fa_channels=8, fa_width=16, corr=False, rot_head="vn_svd",
                   head_trans="vector", vn_head_channels=(8, 4), head_hidden=16, recon=False, adv=False, te=False)
CFG = dataclasses.replace(BASE, object_pose=True)
REFINED = dataclasses.replace(BASE, contact_head=True, refine_iters=3, refine_fraction=0.5, object_pose=True)

posed = lambda R, t, x: jnp.einsum("bpij,bpnj->bpni", R, x) + t[:, :, None]


def test_object_stage_config_drops_the_first_stage_options():
    sub = object_stage_config(REFINED)
    assert sub == BASE
    assert not (sub.contact_head or sub.refine_iters or sub.object_pose)
    params = jax.eval_shape(lambda: ja.init_params(jax.random.PRNGKey(0), REFINED))
    plain = jax.eval_shape(lambda: ja.init_params(jax.random.PRNGKey(0), BASE))
    chex.assert_trees_all_equal_shapes(params["gen"]["object"], plain["gen"])
    assert "contact" in params["gen"]["encoder"] and "contact" not in plain["gen"]["encoder"]


@pytest.fixture(scope="module")
def bars():
    """Random parameters with the object stage, 2 bar objects of 3 parts, the jitted forward
    and its output (one compilation for the tests below)."""
    params = ja.init_params(jax.random.PRNGKey(0), CFG)
    fwd = jax.jit(lambda pts, m: forward(params, pts, m, CFG))
    b = bar_samples(2, P=3, N=40, seed=5, min_parts=3)
    pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
    return params, fwd, pts, mask, fwd(pts, mask)


def test_the_object_stage_moves_the_assembly_as_one_by_the_pose_of_the_union(bars):
    """Hand check: the union of the first stage's posed parts, posed by the object model on its
    own, gives ``(S, u)``; every part ends at ``(S R_i, S t_i + u)``, so the parts keep their
    poses relative to each other."""
    params, _, pts, mask, out = bars
    R1, t1 = out["rot_parts"], out["trans_parts"]
    union = posed(R1, t1, pts).reshape(2, 1, 120, 3)
    obj = jax.jit(lambda u: forward({"gen": params["gen"]["object"]}, u, jnp.ones((2, 1), bool), BASE))(union)
    S, u = obj["rot"][:, 0], obj["trans"][:, 0]
    assert float(jnp.min(g.geodesic_distance(S, jnp.eye(3)))) > 1e-2       # the stage does move the object
    chex.assert_trees_all_close(out["rot"], jnp.einsum("bij,bpjk->bpik", S, R1), atol=1e-5, rtol=0)
    chex.assert_trees_all_close(out["trans"], jnp.einsum("bij,bpj->bpi", S, t1) + u[:, None], atol=1e-5, rtol=0)
    rel = lambda R, i: jnp.einsum("bji,bjk->bik", R[:, 0], R[:, i])
    for i in (1, 2):
        chex.assert_trees_all_close(rel(out["rot"], i), rel(R1, i), atol=1e-5, rtol=0)


def test_padded_slots_repeat_the_real_parts_round_robin():
    """With 2 real parts in 4 slots, the union is parts 0, 1, 0, 1: the same cloud as 2 real parts
    given twice, so the object stage gives what it gives for that 4-part input."""
    params, cfg = ja.init_params(jax.random.PRNGKey(2), CFG), CFG
    b = bar_samples(1, P=2, N=30, seed=3, min_parts=2)
    pts, mask = jnp.asarray(b["points"]), jnp.asarray(b["mask"])
    R = g.random_rotation(jax.random.PRNGKey(3), (1, 2))
    t = jax.random.normal(jax.random.PRNGKey(4), (1, 2, 3))
    pad = lambda x: jnp.concatenate([x, jnp.zeros_like(x)], axis=1)
    padded_pts, padded_mask = pad(pts), jnp.array([[True, True, False, False]])
    Rp = jnp.concatenate([R, jnp.broadcast_to(jnp.eye(3), (1, 2, 3, 3))], axis=1)
    stage = jax.jit(lambda *a: ja.model.object_pose(params["gen"]["object"], *a, cfg))    # one compilation
    Rpad, tpad = stage(padded_pts, padded_mask, Rp, pad(t))
    Rtw, ttw = stage(jnp.concatenate([pts, pts], 1), jnp.ones((1, 4), bool), jnp.concatenate([R, R], 1),
                     jnp.concatenate([t, t], 1))
    chex.assert_trees_all_close(Rpad[:, :2], Rtw[:, :2], atol=1e-5, rtol=0)
    chex.assert_trees_all_close(tpad[:, :2], ttw[:, :2], atol=1e-5, rtol=0)
    chex.assert_trees_all_close(Rpad[:, 2:], jnp.broadcast_to(jnp.eye(3), (1, 2, 3, 3)), atol=0, rtol=0)
    assert float(jnp.max(jnp.abs(tpad[:, 2:]))) == 0.0


def test_assembly_with_the_object_stage_keeps_the_contract(bars):
    """Every part moved by its own uniformly random rotation and shift: the assembly is unchanged;
    the order of the parts does not matter; jit, vmap and unbatched inputs agree (padding:
    test_padded_slots_repeat_the_real_parts_round_robin)."""
    params, fwd, pts, mask, out = bars
    assert float(jnp.max(jnp.abs(out["rot"] - out["rot_parts"]))) > 1e-3       # the object stage moved them
    moved = pts
    for i in range(2):
        for p in range(3):
            Q = g.random_rotation(jax.random.PRNGKey(10 * i + p))
            c = moved[i, p].mean(0)
            shift = 0.3 * jax.random.normal(jax.random.PRNGKey(50 + 3 * i + p), (3,))
            moved = moved.at[i, p].set((moved[i, p] - c) @ Q.T + c + shift)
    out_m = fwd(moved, mask)
    chex.assert_trees_all_close(posed(out_m["rot"], out_m["trans"], moved), posed(out["rot"], out["trans"], pts),
                                atol=2e-3, rtol=0)
    perm = jnp.array([2, 0, 1])
    out_p = fwd(pts[:, perm], mask[:, perm])
    chex.assert_trees_all_close(posed(out_p["rot"], out_p["trans"], pts[:, perm]),
                                posed(out["rot"], out["trans"], pts)[:, perm], atol=2e-3, rtol=0)
    # jit, vmap and unbatched inputs through ja.assemble
    R, t = ja.assemble(params, pts[0], mask[0], CFG)
    Rv, tv = jax.vmap(lambda x, m: ja.assemble(params, x, m, CFG))(pts, mask)
    chex.assert_trees_all_close((R, t), (Rv[0], tv[0]), atol=1e-4, rtol=0)
    chex.assert_trees_all_close((Rv, tv), (out["rot"], out["trans"]), atol=1e-4, rtol=0)


def test_training_refuses_the_inference_stage(tmp_path):
    from jax_assembly.train import ArrayBatchSource, train

    config = dataclasses.replace(ja.presets.get("smoke"), model=CFG)
    with pytest.raises(ValueError, match="data.whole_object"):
        train(config, str(tmp_path / "run"), ArrayBatchSource(bar_samples(4, P=2, N=16), 2), progress=False)


def test_attach_object_pose_joins_two_checkpoints(tmp_path):
    first = Config(name="first", model=dataclasses.replace(BASE, contact_head=True))
    obj = Config(name="obj", model=BASE, data=DataConfig(whole_object=True, num_points=80))
    p1, p2 = ja.init_params(jax.random.PRNGKey(5), first), ja.init_params(jax.random.PRNGKey(6), obj)
    save_params(str(tmp_path / "first"), p1, first)
    save_params(str(tmp_path / "obj"), p2, obj)
    dest = attach_object_pose(str(tmp_path / "first"), str(tmp_path / "obj"), str(tmp_path / "joined"),
                              ["train.lr=0.5"])
    params, config = load_checkpoint(dest)
    assert config.model.object_pose and config.model.contact_head and config.train.lr == 0.5
    assert config.name == "obj"
    chex.assert_trees_all_close(params["gen"]["object"]["head"], p2["gen"]["head"], atol=0, rtol=0)
    chex.assert_trees_all_close(params["gen"]["encoder"], p1["gen"]["encoder"], atol=0, rtol=0)
    b = bar_samples(2, P=2, N=40, seed=7, min_parts=2)
    R, t = ja.assemble(params, b["points"], b["mask"], config)
    assert np.all(np.isfinite(np.asarray(R))) and np.all(np.isfinite(np.asarray(t)))
    # a joined checkpoint gives its object stage to another first stage
    p3 = ja.init_params(jax.random.PRNGKey(8), first)
    save_params(str(tmp_path / "first2"), p3, first)
    again, config2 = load_checkpoint(attach_object_pose(str(tmp_path / "first2"), dest, str(tmp_path / "joined2")))
    assert config2.model.object_pose and config2.name == "obj"
    chex.assert_trees_all_close(again["gen"]["object"], params["gen"]["object"], atol=0, rtol=0)
    chex.assert_trees_all_close(again["gen"]["encoder"], p3["gen"]["encoder"], atol=0, rtol=0)
    # the object model must come from whole objects and share the architecture
    save_params(str(tmp_path / "parts_only"), p2, dataclasses.replace(obj, data=DataConfig()))
    with pytest.raises(ValueError, match="whole_object"):
        attach_object_pose(str(tmp_path / "first"), str(tmp_path / "parts_only"), str(tmp_path / "x"))
    wide = dataclasses.replace(obj, model=dataclasses.replace(BASE, fa_width=24))
    save_params(str(tmp_path / "wide"), ja.init_params(jax.random.PRNGKey(6), wide), wide)
    with pytest.raises(ValueError, match="model.fa_width"):
        attach_object_pose(str(tmp_path / "first"), str(tmp_path / "wide"), str(tmp_path / "y"))
