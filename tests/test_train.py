"""Losses, dual optimisers, train step, checkpoints and exact resume on a tiny config."""
import dataclasses
import functools
import json
import os
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jax_assembly as ja
from jax_assembly import losses
from jax_assembly.train import objective
from jax_assembly.train import (ArrayBatchSource, NonFiniteLossError, create_state, disc_step, gen_step,
                                load_checkpoint, train)
from jax_assembly.batch import BATCH_KEYS
from jax_assembly.config import ModelConfig
from jax_assembly.testing import float32_atol
from conftest import bar_samples, tiny_config


def _trees_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.fixture(scope="module")
def data():
    return bar_samples(8, seed=0)


def _batch(data, n=4):
    return {k: jnp.asarray(data[k][:n]) for k in BATCH_KEYS}


def test_generator_and_discriminator_steps_touch_only_their_own_state(data):
    cfg = tiny_config()
    s0 = create_state(jax.random.PRNGKey(0), cfg)
    s1, m, aux = jax.jit(lambda s, b: gen_step(s, b, cfg))(s0, _batch(data))
    assert _trees_equal(s1.params["disc"], s0.params["disc"])
    assert _trees_equal(s1.opt_disc, s0.opt_disc)
    assert not _trees_equal(s1.params["gen"], s0.params["gen"])
    assert not _trees_equal(s1.opt_gen, s0.opt_gen)
    s2, dm = jax.jit(lambda s, a: disc_step(s, a, cfg))(s1, aux)
    assert _trees_equal(s2.params["gen"], s1.params["gen"])
    assert _trees_equal(s2.opt_gen, s1.opt_gen)
    assert not _trees_equal(s2.params["disc"], s1.params["disc"])
    assert not _trees_equal(s2.opt_disc, s1.opt_disc)
    expected = {"loss", "loss/rot", "loss/trans", "loss/point", "loss/recon", "loss/embed", "loss/adv"}
    assert expected <= set(m)
    assert np.isfinite(float(dm["loss/disc"]))


@functools.lru_cache(maxsize=None)
def _compiled_loss(cfg):
    return jax.jit(lambda p, b, k: objective.generator_loss(p, b, k, cfg))


def _jit_loss(params, batch, key, cfg):
    """``objective.generator_loss`` compiled once per config (op-by-op dispatch of the model is slow)."""
    return _compiled_loss(cfg)(params, batch, key)


def test_loss_terms_follow_switches_and_weights(data):
    """Distinct weights per term: the total must be exactly the weighted sum, and switching a
    module off (or a weight to 0) must drop its term."""
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, te=False, adv=False),
                              loss=dataclasses.replace(cfg.loss, rot=0.7, trans=3.0, point=0.2, recon=0.0))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    total, (terms, _) = _jit_loss(params, _batch(data), jax.random.PRNGKey(1), cfg)
    assert set(terms) == {"rot", "trans", "point"}
    expect = 0.7 * terms["rot"] + 3.0 * terms["trans"] + 0.2 * terms["point"]
    np.testing.assert_allclose(float(total), float(expect), rtol=1e-6)
    # the same parameters with other weights: the same terms, another total
    cfg2 = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, rot=1.0, trans=1.0, point=1.0))
    total2, (terms2, _) = _jit_loss(params, _batch(data), jax.random.PRNGKey(1), cfg2)
    np.testing.assert_allclose(float(total2), float(sum(terms2.values())), rtol=1e-6)
    assert abs(float(total2) - float(total)) > 1e-3


def test_loss_terms_against_independent_references(data):
    """generator_loss's rotation, translation and point terms recomputed from the model's own
    predictions with scipy (geodesic angle of the relative rotation, squared error, chamfer
    by k-d tree), on a batch with a padded part."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, te=False, adv=False, recon=False))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    b = _batch(data)
    assert not bool(np.asarray(b["mask"]).all())  # the fixture has padded parts
    _, (terms, aux) = objective.generator_loss(params, b, jax.random.PRNGKey(1), cfg)
    R, t = np.asarray(aux["rot"], np.float64), np.asarray(aux["trans"], np.float64)
    pts, mask = np.asarray(b["points"], np.float64), np.asarray(b["mask"])
    Rg, tg = np.asarray(b["rot"], np.float64), np.asarray(b["trans"], np.float64)
    rot, tr, pt = [], [], []
    for i, p in zip(*np.nonzero(mask)):
        rot.append(Rotation.from_matrix(R[i, p].T @ Rg[i, p]).magnitude())
        tr.append(np.sum((t[i, p] - tg[i, p]) ** 2))
        a, g = pts[i, p] @ R[i, p].T + t[i, p], pts[i, p] @ Rg[i, p].T + tg[i, p]
        pt.append(np.mean(cKDTree(g).query(a)[0] ** 2) + np.mean(cKDTree(a).query(g)[0] ** 2))
    np.testing.assert_allclose(float(terms["rot"]), np.mean(rot), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(terms["trans"]), np.mean(tr), rtol=1e-4)
    np.testing.assert_allclose(float(terms["point"]), np.mean(pt), rtol=1e-4)


def test_generator_loss_ignores_padding_and_part_order(data):
    """Two more padded parts (holding garbage), or the parts of each object permuted: the same
    deterministic terms (the TE and adversarial terms subsample points at random, so they
    are switched off here)."""
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, te=False, adv=False),
                              data=dataclasses.replace(cfg.data, max_parts=5))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    b = {k: np.asarray(v) for k, v in _batch(data).items()}
    key = jax.random.PRNGKey(1)
    _, (ref, _) = _jit_loss(params, b, key, cfg)
    B, P, N, _ = b["points"].shape
    pad = {"points": np.concatenate([b["points"], np.random.default_rng(0).normal(size=(B, 2, N, 3))], 1),
           "mask": np.concatenate([b["mask"], np.zeros((B, 2), bool)], 1),
           "rot": np.concatenate([b["rot"], np.tile(np.eye(3), (B, 2, 1, 1))], 1),
           "trans": np.concatenate([b["trans"], np.ones((B, 2, 3))], 1)}
    perm = np.array([2, 0, 1])
    permuted = {k: v[:, perm] for k, v in b.items()}
    for other in (pad, permuted):
        other = {k: jnp.asarray(v, jnp.float32 if k != "mask" else bool) for k, v in other.items()}
        _, (terms, _) = _jit_loss(params, other, key, cfg)
        for k in ref:
            np.testing.assert_allclose(float(terms[k]), float(ref[k]), rtol=2e-5, atol=1e-7, err_msg=k)


def test_learning_rate_schedule_and_clipping_match_their_definitions():
    from jax_assembly.train.state import make_optimizers, make_schedule
    cfg = tiny_config(steps=100, warmup_steps=10, lr=2e-3, clip_norm=0.5)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, schedule="cosine", final_lr_fraction=0.1))
    sched = make_schedule(2e-3, cfg)
    for step in (0, 5, 10, 55, 100):
        if step < 10:
            want = 2e-3 * step / 10
        else:
            frac = (step - 10) / 90
            want = 2e-3 * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * frac)))
        np.testing.assert_allclose(float(sched(step)), want, rtol=1e-5, err_msg=str(step))
    # clipping: the first Adam update equals -lr * sign(g) for any g, so test the clipped
    # gradient itself: the optimiser state's first moment after one step is (1 - b1) * clip(g)
    tx, _ = make_optimizers(cfg)
    g = {"w": jnp.array([3.0, 4.0])}  # norm 5 -> clipped to norm 0.5
    state = tx.init(g)
    _, state = tx.update(g, state, g)
    mu = np.asarray(state[1][0].mu["w"])
    np.testing.assert_allclose(mu, 0.1 * np.array([0.3, 0.4]), rtol=1e-5)


def test_subsample_valid_draws_distinct_valid_points():
    mask = jnp.array([[True, False, True], [False, True, False]])
    idx, valid = objective.subsample_valid(jax.random.PRNGKey(0), mask, 4, 6)
    idx, valid = np.asarray(idx), np.asarray(valid)
    part = idx // 4
    assert np.asarray(mask)[0][part[0]].all() and len(set(idx[0])) == 6
    # object 1 has only 4 valid points: 2 draws are flagged invalid, the valid ones are real
    assert valid[1].sum() == 4 and np.asarray(mask)[1][part[1][valid[1]]].all()


def test_adversarial_losses_match_definitions(data):
    cfg = tiny_config()
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    total, (terms, aux) = objective.generator_loss(params, _batch(data), jax.random.PRNGKey(1), cfg)
    s_fake = ja.model.discriminate(params["disc"], aux["fake"], aux["valid"], cfg.model)
    s_real = ja.model.discriminate(params["disc"], aux["real"], aux["valid"], cfg.model)
    np.testing.assert_allclose(float(terms["adv"]), float(jnp.mean(jnp.abs(s_fake - 1))), rtol=1e-6)
    ld = objective.discriminator_loss(params["disc"], aux["fake"], aux["real"], aux["valid"], cfg)
    np.testing.assert_allclose(float(ld), float(jnp.mean(jnp.abs(s_fake)) + jnp.mean(jnp.abs(s_real - 1))), rtol=1e-6)


def _records(workdir, split="train"):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [r for r in map(json.loads, f) if r["split"] == split]


def test_smoke_training_lowers_the_loss(tmp_path, data):
    cfg = tiny_config(steps=60, log_every=10, ckpt_every=0, lr=3e-3)
    src = ArrayBatchSource({k: data[k] for k in BATCH_KEYS}, batch_size=4, seed=0)
    train(cfg, str(tmp_path), src, progress=False, log=lambda s: None)
    recs = _records(str(tmp_path))
    first, last = recs[0], recs[-1]
    assert last["loss"] < 0.8 * first["loss"], (first["loss"], last["loss"])
    # not only the total: the pose terms the benchmark measures fall too
    for k in ("loss/trans", "loss/point"):
        assert last[k] < first[k], (k, first[k], last[k])


def test_interrupted_and_resumed_run_gives_the_same_losses(tmp_path, data):
    """A run with a warm-up, a cosine schedule, clipping and validation every 2 steps, stopped
    at step 3 and resumed, against the same run uninterrupted: the same losses, learning
    rates, parameters, validation records and best checkpoint (restored schedule position,
    optimiser moments, best-checkpoint history)."""
    cfg = tiny_config(steps=6, log_every=1, ckpt_every=3, eval_every=2, lr=3e-3, schedule="cosine",
                      warmup_steps=2, clip_norm=1.0)
    src = lambda: ArrayBatchSource({k: data[k] for k in BATCH_KEYS}, batch_size=4, seed=0)
    val = lambda: [{k: data[k][4:8] for k in BATCH_KEYS + ("category", "sample_id")}]
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    full = train(cfg, a, src(), val, progress=False, log=lambda s: None)
    train(cfg, b, src(), val, progress=False, log=lambda s: None, stop_at=3)
    logs = []
    resumed = train(cfg, b, src(), val, progress=False, log=logs.append)
    assert any("resumed from step 3" in s for s in logs)
    ra, rb = _records(a), _records(b)
    assert [r["step"] for r in rb] == [1, 2, 3, 4, 5, 6]
    assert "lr" in ra[0] and len({r["lr"] for r in ra}) == 6  # the schedule moves at every step
    # the same program on the same inputs: equal up to float32 roundings of each value's size
    # (the steps after the resume run in another compiled call)
    rtol = float32_atol(1.0, depth=8, width=32)
    for x, y in zip(ra, rb):
        chex.assert_trees_all_close({k: v for k, v in y.items() if k.startswith(("loss", "lr"))},
                                    {k: v for k, v in x.items() if k.startswith(("loss", "lr"))},
                                    rtol=rtol, atol=0.0, custom_message=f"step {x['step']}")
    assert _trees_equal(full.params, resumed.params)
    va, vb = _records(a, "val"), _records(b, "val")
    assert [r["step"] for r in va] == [r["step"] for r in vb] == [2, 4, 6]
    for x, y in zip(va, vb):
        chex.assert_trees_all_close({k: v for k, v in y.items() if isinstance(v, float) and k != "time"},
                                    {k: v for k, v in x.items() if isinstance(v, float) and k != "time"},
                                    rtol=rtol, atol=1e-7, custom_message=f"val at step {x['step']}")
    from jax_assembly.train.checkpoint import resolve_checkpoint_dir
    best_a, best_b = (resolve_checkpoint_dir(w) for w in (a, b))
    assert os.path.basename(best_a) == os.path.basename(best_b) and os.path.basename(os.path.dirname(best_b)) == "best"
    assert _trees_equal(load_checkpoint(best_a)[0], load_checkpoint(best_b)[0])
    # the checkpoint reloads for inference with its config, without the training code path
    params, config = load_checkpoint(os.path.join(b, "checkpoints"))
    assert config == cfg
    pts, mask = data["points"][:2], data["mask"][:2]
    chex.assert_trees_all_close(ja.assemble(params, pts, mask, config), ja.assemble(resumed.params, pts, mask, cfg),
                                rtol=0.0, atol=float32_atol(1.0, depth=8, width=32))


def test_non_finite_loss_aborts_naming_the_term(tmp_path, data):
    cfg = tiny_config(steps=3, ckpt_every=0)
    bad = {k: np.array(data[k]) for k in BATCH_KEYS}
    bad["trans"][:, 0] = np.nan
    with pytest.raises(NonFiniteLossError, match="loss/trans"):
        train(cfg, str(tmp_path), ArrayBatchSource(bad, 4), progress=False, log=lambda s: None)


_DP_SCRIPT = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, {tests!r})
from conftest import bar_samples, tiny_config
from jax_assembly.train import create_state, make_train_step, make_mesh, shard_batch
assert len(jax.devices()) == 2, jax.devices()
cfg = tiny_config()
data = bar_samples(4, seed=0)
out = {{}}
for name, mesh in (("one", None), ("two", make_mesh())):
    state = create_state(jax.random.PRNGKey(0), cfg)
    if mesh is not None:
        from jax.sharding import NamedSharding, PartitionSpec as P
        state = jax.device_put(state, NamedSharding(mesh, P()))
    step = make_train_step(cfg, mesh)
    losses = []
    for _ in range(3):
        state, m = step(state, shard_batch(data, mesh))
        losses.append(float(m["loss"]))
    out[name] = losses
    if mesh is not None:
        out["sharded"] = str(shard_batch(data, mesh)["points"].sharding.spec)
print(json.dumps(out))
"""


def test_data_parallel_matches_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    tests = os.path.dirname(os.path.abspath(__file__))
    res = subprocess.run([sys.executable, "-c", _DP_SCRIPT.format(tests=tests)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert "data" in out["sharded"]
    np.testing.assert_allclose(out["two"], out["one"], rtol=1e-5)


@pytest.mark.parametrize("head", ["mlp", "vn"])
def test_equivariance_error_of_a_model(head):
    from jax_assembly.train.evaluate import assembly_equivariance
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, rot_head=head))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    data = bar_samples(4, seed=3)
    batches = [{k: data[k] for k in ("points", "mask", "rot", "trans")}]
    e = assembly_equivariance(params, cfg, batches)
    assert e["num_objects"] == 4
    assert e["others_max"] < 1e-4  # other parts never move: H_j is invariant to part 0's pose
    if head == "vn":
        assert e["own_max"] < 1e-4
    else:
        assert e["own_mean"] > 1e-3


def test_best_checkpoint_is_highest_pa_then_lowest_chamfer():
    from jax_assembly.train.checkpoint import _best_score
    runs = {"a": {"pa": 0.0, "cd": 0.05}, "b": {"pa": 0.0, "cd": 0.03}, "c": {"pa": 0.01, "cd": 0.09}}
    order = sorted(runs, key=lambda k: _best_score(runs[k]), reverse=True)
    assert order == ["c", "b", "a"]


def test_save_best_breaks_pa_ties_by_chamfer(tmp_path):
    from jax_assembly.train.checkpoint import Checkpointer
    cfg = tiny_config()
    state = create_state(jax.random.PRNGKey(0), cfg)
    ck = Checkpointer(str(tmp_path), cfg)
    try:
        for step, cd in ((1, 0.05), (2, 0.03), (3, 0.04)):  # equal PA: the lowest CD (step 2) must win
            ck.save_best(state.replace(step=jnp.asarray(step, jnp.int32)), {"pa": 0.0, "cd": cd})
        assert ck.best.best_step() == 2
    finally:
        ck.close()


def test_discriminator_trains_only_when_the_generator_uses_it(data):
    from jax_assembly.config import override
    from jax_assembly.train.step import make_train_step
    for adv, moves in ((0.05, True), (0.0, False)):
        cfg = override(tiny_config(), [f"loss.adv={adv}"])
        s0 = create_state(jax.random.PRNGKey(0), cfg)
        d0 = jax.tree_util.tree_map(np.asarray, s0.params["disc"])
        s1, m = make_train_step(cfg)(s0, _batch(data))
        assert ("loss/disc" in m) == moves
        assert _trees_equal(s1.params["disc"], d0) != moves
    with pytest.raises(KeyError, match="unknown config key 'loss.disc'"):
        override(tiny_config(), ["loss.disc=2.0"])


def test_metrics_log_training_and_evaluation_time_separately(data, tmp_path, monkeypatch):
    """Each evaluation advances a fake clock by 100 s and each training step by 1 s: the
    train records must add up to the step time only, the val records to the eval time."""
    from jax_assembly.train import loop
    clock = {"t": 0.0}
    monkeypatch.setattr(loop.time, "time", lambda: clock["t"])
    cfg = tiny_config(steps=6, eval_every=2, log_every=2, ckpt_every=0)
    source = ArrayBatchSource({k: data[k] for k in BATCH_KEYS}, 4)

    class Ticking:  # one clock second per training batch drawn
        def iterate(self, start):
            for b in source.iterate(start):
                clock["t"] += 1.0
                yield b

    def val():
        clock["t"] += 100.0
        return [{k: data[k][:4] for k in ("points", "mask", "rot", "trans", "category", "sample_id")}]

    train(cfg, str(tmp_path), Ticking(), val, progress=False, log=lambda *_: None)
    recs = [json.loads(ln) for ln in open(tmp_path / "metrics.jsonl")]
    train_s = sum(r["time"] for r in recs if r["split"] == "train")
    val_s = [r["time"] for r in recs if r["split"] == "val"]
    assert train_s == pytest.approx(6.0) and val_s == [pytest.approx(100.0)] * 3


def test_best_azimuth_undoes_a_rotation_of_the_whole_object_about_z():
    from jax_assembly.data.shapes import REVOLUTION_CATEGORIES
    from jax_assembly import presets
    assert presets.REVOLUTION == REVOLUTION_CATEGORIES
    rng = np.random.default_rng(0)
    B, P = 4, 3
    Rg = jnp.asarray(ja.geometry.random_rotation(jax.random.PRNGKey(0), (B, P)))
    tg = jnp.asarray(rng.normal(size=(B, P, 3)), jnp.float32)
    phi = np.array([0.3, -2.0, 2.9, 1.0])
    Rz = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) for a in phi])
    Rz = jnp.asarray(Rz, jnp.float32)
    Rp, tp = jnp.einsum("bij,bpjk->bpik", Rz, Rg), jnp.einsum("bij,bpj->bpi", Rz, tg)
    mask = jnp.array([[True, True, True], [True, True, False], [True, True, True], [True, True, True]])
    free = jnp.array([True, True, True, False])
    R2, t2 = losses.best_azimuth(Rp, tp, Rg, tg, mask, free)
    m = np.asarray(mask)[:3]
    np.testing.assert_allclose(np.asarray(R2)[:3][m], np.asarray(Rg)[:3][m], atol=1e-5)
    np.testing.assert_allclose(np.asarray(t2)[:3][m], np.asarray(tg)[:3][m], atol=1e-5)
    np.testing.assert_allclose(np.asarray(R2)[3], np.asarray(Rp)[3])  # not flagged: unchanged
    # a turn of the whole prediction about x (no translations) is not an azimuth: it comes back
    # unchanged (the closed form's angle is exactly 0 there: M = P Rx has M_xy = M_yx = 0)
    Rx = jnp.asarray(Rotation.from_rotvec([0.9, 0.0, 0.0]).as_matrix(), jnp.float32)
    Rq = jnp.einsum("ij,bpjk->bpik", Rx, Rg)
    zero = jnp.zeros_like(tg)
    R3, t3 = losses.best_azimuth(Rq, zero, Rg, zero, mask, jnp.ones(B, bool))
    chex.assert_trees_all_close((R3, t3), (Rq, zero), rtol=0.0, atol=float32_atol(1.0, depth=2, width=3 * P))
    # a rotation about another axis is not undone, and the loss then stays positive
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, te=False, adv=False, recon=False))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    b = dict(_batch(bar_samples(4, seed=5)))
    _, (plain, _) = _jit_loss(params, b, jax.random.PRNGKey(1), cfg)
    _, (free_terms, _) = _jit_loss(params, {**b, "azimuth_free": jnp.ones(4, bool)},
                                               jax.random.PRNGKey(1), cfg)
    assert float(free_terms["rot"]) <= float(plain["rot"]) + 1e-6


def test_symmetric_loss_modes_only_bring_the_poses_closer():
    """With ``loss.symmetric`` the pose terms see the predictions turned to the closest
    symmetric copy of the target: the chordal pose error ``|R - R_gt|^2 + |t - t_gt|^2``
    can only go down (per part with "part", per object with "object"), and goes down here
    (the bars, 128 points a part, are symmetric under a half turn about z); unknown modes
    and tolerances that would refuse the identity are refused."""
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, te=False, adv=False, recon=False))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    b = dict(_batch(bar_samples(4, N=128, seed=5)))
    m = np.asarray(b["mask"], bool)

    def chordal(aux):  # B x P
        R, t = np.asarray(aux["rot"]), np.asarray(aux["trans"])
        return (np.sum((R - np.asarray(b["rot"])) ** 2, axis=(-1, -2))
                + np.sum((t - np.asarray(b["trans"])) ** 2, axis=-1)) * m

    _, (_, plain) = _jit_loss(params, b, jax.random.PRNGKey(1), cfg)
    for mode in ("part", "object"):
        c = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, symmetric=mode))
        _, (_, aux) = _jit_loss(params, b, jax.random.PRNGKey(1), c)
        before, after = chordal(plain), chordal(aux)
        assert np.all(after.sum(1) <= before.sum(1) + 1e-5)
        if mode == "part":  # (one turn per object helps none of these random predictions:
            # test_losses.py covers that mode on constructed poses)
            assert np.all(after <= before + 1e-5)
            assert after.sum() < before.sum() - 1e-3
    with pytest.raises(ValueError, match="unknown loss.symmetric"):
        dataclasses.replace(cfg.loss, symmetric="yes")
    with pytest.raises(ValueError, match="sym_tolerance"):
        dataclasses.replace(cfg.loss, sym_tolerance=0.9)


def test_batch_arrays_name_a_missing_key():
    from jax_assembly.batch import arrays
    b = {"points": 0, "mask": 1, "rot": 2, "trans": 3, "azimuth_free": 4, "category": "x"}
    assert set(arrays(b)) == {"points", "mask", "rot", "trans", "azimuth_free"}
    assert set(arrays(b, optional=False)) == set(BATCH_KEYS)
    with pytest.raises(KeyError, match="lacks rot"):
        arrays({"points": 0, "mask": 1, "trans": 3})


def test_checkpoint_with_parameters_the_model_no_longer_builds_still_loads(tmp_path):
    """A run without part correlation saved with a G projection (as runs made before the
    projection became optional were): it loads, the unused entry is dropped, the rest is exact."""
    from jax_assembly.train import load_checkpoint, save_params
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, corr=False))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    assert "g_proj" not in params["gen"]
    with_corr = ja.init_params(jax.random.PRNGKey(0), dataclasses.replace(cfg.model, corr=True))
    stored = {"gen": dict(params["gen"], g_proj=with_corr["gen"]["g_proj"])}
    save_params(str(tmp_path / "old"), stored, cfg)
    loaded, loaded_cfg = load_checkpoint(str(tmp_path / "old"))
    assert loaded_cfg.model.corr is False and set(loaded["gen"]) == set(params["gen"])
    for a, b in zip(jax.tree_util.tree_leaves(loaded["gen"]), jax.tree_util.tree_leaves(params["gen"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_warm_start_takes_the_parameters_and_starts_fresh_optimisers(tmp_path, data):
    from jax_assembly.train import warm_start
    cfg = tiny_config(steps=6, log_every=1, ckpt_every=3)  # the resume test's: one compiled step for both
    src = lambda: ArrayBatchSource({k: data[k] for k in BATCH_KEYS}, batch_size=4, seed=0)
    source = train(cfg, str(tmp_path / "a"), src(), progress=False, log=lambda s: None, stop_at=3)
    fresh = create_state(jax.random.PRNGKey(1), cfg)
    assert not _trees_equal(fresh.params, source.params)
    warm = warm_start(fresh, str(tmp_path / "a"), cfg)
    assert _trees_equal(warm.params, source.params)       # both the generator and the discriminator
    assert int(warm.step) == 0 and _trees_equal(warm.rng, fresh.rng)
    assert _trees_equal(warm.opt_gen, fresh.opt_gen) and _trees_equal(warm.opt_disc, fresh.opt_disc)
    assert not _trees_equal(warm.opt_gen, source.opt_gen)  # the source's Adam moments are not carried over

    # through train(): a new work dir starts from the source's parameters ...
    warm_cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, init_from=str(tmp_path / "a")))
    logs = []
    got = train(warm_cfg, str(tmp_path / "b"), src(), progress=False, log=logs.append, stop_at=0)
    assert any("train.init_from" in s for s in logs) and _trees_equal(got.params, source.params)
    # ... and a work dir with a checkpoint resumes it instead
    train(cfg, str(tmp_path / "c"), src(), progress=False, log=lambda s: None, stop_at=2)
    logs = []
    resumed = train(warm_cfg, str(tmp_path / "c"), src(), progress=False, log=logs.append, stop_at=2)
    assert any("resumed from step 2" in s for s in logs) and not any("train.init_from" in s for s in logs)
    assert not _trees_equal(resumed.params["gen"], source.params["gen"])

    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, feat_dim=2 * cfg.model.feat_dim))
    with pytest.raises(ValueError, match="does not match this config's model"):
        warm_start(create_state(jax.random.PRNGKey(0), other), str(tmp_path / "a"), other)


def test_partial_warm_start_adds_a_head_to_a_trained_model(tmp_path, data):
    from jax_assembly.train import warm_start
    from jax_assembly.train.loop import fresh_parameters
    cfg = tiny_config(steps=2, log_every=1, ckpt_every=1)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, encoder="fa", fa_channels=4, fa_width=8))
    src = lambda: ArrayBatchSource({k: data[k] for k in BATCH_KEYS}, batch_size=4, seed=0)
    source = train(cfg, str(tmp_path / "a"), src(), progress=False, log=lambda s: None, stop_at=1)
    bigger = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, contact_head=True))
    fresh = create_state(jax.random.PRNGKey(1), bigger)
    flat = lambda t: {jax.tree_util.keystr(p): np.asarray(a) for p, a in jax.tree_util.tree_flatten_with_path(t)[0]}
    new_keys = set(flat(fresh.params["gen"])) - set(flat(source.params["gen"]))
    assert new_keys and all("contact" in k for k in new_keys)
    # without init_partial the added head is refused, with a hint
    with pytest.raises(ValueError, match="init_partial"):
        warm_start(fresh, str(tmp_path / "a"), bigger)
    part = dataclasses.replace(bigger, train=dataclasses.replace(bigger.train, init_partial=True))
    assert fresh_parameters(fresh, str(tmp_path / "a")) == sorted(new_keys)
    warm = warm_start(fresh, str(tmp_path / "a"), part)
    got, old, init = flat(warm.params["gen"]), flat(source.params["gen"]), flat(fresh.params["gen"])
    assert set(got) == set(init)
    for k in got:   # the checkpoint's parameters taken, the new head's as initialised
        np.testing.assert_array_equal(got[k], old[k] if k in old else init[k], err_msg=k)
    assert _trees_equal(warm.params["disc"], source.params["disc"])
    # a parameter of the checkpoint with another shape is still refused
    wider = dataclasses.replace(part, model=dataclasses.replace(part.model, feat_dim=2 * part.model.feat_dim))
    with pytest.raises(ValueError, match="same shape"):
        warm_start(create_state(jax.random.PRNGKey(0), wider), str(tmp_path / "a"), wider)
    # through train(): the log names the parameters left initialised
    logs = []
    train(dataclasses.replace(part, train=dataclasses.replace(part.train, init_from=str(tmp_path / "a"))),
          str(tmp_path / "b"), src(), progress=False, log=logs.append, stop_at=0)
    assert any("kept their initialisation" in s and sorted(new_keys)[0] in s for s in logs)


def test_train_step_is_shared_by_configs_that_differ_only_outside_the_step():
    from jax_assembly.train import make_train_step
    cfg = tiny_config()
    same = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, log_every=7, eval_every=9, ckpt_every=11,
                                                              init_from="somewhere", init_partial=True))
    assert make_train_step(same) is make_train_step(cfg)
    for change in (dict(lr=2 * cfg.train.lr), dict(clip_norm=0.5), dict(steps=cfg.train.steps + 1)):
        other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **change))
        assert make_train_step(other) is not make_train_step(cfg), change


def test_resume_drops_entries_the_model_no_longer_builds(tmp_path):
    """A run checkpointed with a module the model has since made optional (the G projection of
    runs without part correlation): its parameters and both Adam moments hold the extra entry.
    The run resumes; everything else comes back exactly."""
    from jax_assembly.train import Checkpointer, make_optimizers
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, corr=False))
    now = create_state(jax.random.PRNGKey(0), cfg)
    extra = ja.init_params(jax.random.PRNGKey(1), dataclasses.replace(cfg.model, corr=True))["gen"]["g_proj"]
    gen = dict(now.params["gen"], g_proj=extra)
    tx_gen, _ = make_optimizers(cfg)
    opt_gen = tx_gen.init(gen)
    # non-trivial moments, so a restore that dropped or mixed up entries would show
    bump = lambda tree: jax.tree_util.tree_map(lambda a: a + 0.5 if a.dtype == jnp.float32 else a + 3, tree)
    opt_gen = bump(opt_gen)
    old = now.replace(step=jnp.asarray(5, jnp.int32), params={"gen": gen, "disc": now.params["disc"]},
                      opt_gen=opt_gen)
    ck = Checkpointer(str(tmp_path), cfg)
    ck.save(old)
    got = ck.restore_latest(now)
    ck.close()
    assert int(got.step) == 5 and "g_proj" not in got.params["gen"]
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(now)
    assert _trees_equal(got.opt_gen, bump(tx_gen.init(now.params["gen"]))) and _trees_equal(got.params, now.params)
    assert _trees_equal(got.opt_disc, now.opt_disc) and _trees_equal(got.rng, now.rng)


def _scipy_best_turn(R_Px3x3, t_Px3, R_gt, t_gt):
    """The rotation of the whole prediction closest to the ground truth, by scipy: the
    columns of the rotations and the translations aligned as one set of vectors."""
    gt = np.concatenate([np.swapaxes(R_gt, -1, -2).reshape(-1, 3), t_gt])
    pred = np.concatenate([np.swapaxes(R_Px3x3, -1, -2).reshape(-1, 3), t_Px3])
    return Rotation.align_vectors(gt, pred)[0].as_matrix()


def test_best_rotation_undoes_a_rotation_of_the_whole_object_as_scipy_does():
    """A prediction that is the ground truth turned as a whole by a Haar-random rotation comes
    back to it; on noisy predictions the rotation is scipy's ``align_vectors`` of the pose
    columns and translations; objects not flagged come back unchanged."""
    B, P = 4, 3
    Rg = np.asarray(ja.geometry.random_rotation(jax.random.PRNGKey(3), (B, P)), np.float64)
    tg = np.random.default_rng(1).normal(size=(B, P, 3))
    turn = Rotation.random(B, random_state=2).as_matrix()
    Rp, tp = np.einsum("bij,bpjk->bpik", turn, Rg), np.einsum("bij,bpj->bpi", turn, tg)
    mask = np.array([[True, True, True], [True, True, False], [True, True, True], [True, True, True]])
    free = np.array([True, True, True, False])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    R2, t2 = losses.best_rotation(f32(Rp), f32(tp), f32(Rg), f32(tg), jnp.asarray(mask), jnp.asarray(free))
    for b in range(3):
        np.testing.assert_allclose(np.asarray(R2)[b][mask[b]], Rg[b][mask[b]], atol=1e-5)
        np.testing.assert_allclose(np.asarray(t2)[b][mask[b]], tg[b][mask[b]], atol=1e-5)
    np.testing.assert_allclose(np.asarray(R2)[3], Rp[3], atol=1e-6)
    # noisy predictions: the optimal rotation of the pose vectors (columns of R, and t) by scipy
    Rn = np.asarray(ja.geometry.random_rotation(jax.random.PRNGKey(4), (B, P)), np.float64)
    tn = np.random.default_rng(5).normal(size=(B, P, 3))
    R3, t3 = losses.best_rotation(f32(Rn), f32(tn), f32(Rg), f32(tg), jnp.asarray(mask), jnp.ones(B, bool))
    for b in range(B):
        m = mask[b]
        Q = _scipy_best_turn(Rn[b][m], tn[b][m], Rg[b][m], tg[b][m])
        np.testing.assert_allclose(np.asarray(R3)[b][m], Q @ Rn[b][m], atol=1e-4)
        np.testing.assert_allclose(np.asarray(t3)[b][m], tn[b][m] @ Q.T, atol=1e-4)


def test_pose_free_objects_are_scored_on_their_relative_placement():
    """``batch["pose_free"]`` turns the flagged objects' predictions to their best rotation onto
    the ground truth before the pose terms (checked against a numpy geodesic mean after scipy's
    alignment) and leaves the contact term as it is; all False is the plain objective."""
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, model=ModelConfig(encoder="fa", k=6, feat_dim=8, fa_channels=8, fa_width=16,
                                                     corr=False, rot_head="vn_svd", head_trans="vector",
                                                     vn_head_channels=(8, 4), head_hidden=16, recon=False,
                                                     adv=False, te=False, contact_head=True),
                              loss=dataclasses.replace(cfg.loss, contact=1.0))
    params = ja.init_params(jax.random.PRNGKey(0), cfg)
    b = dict(_batch(bar_samples(4, seed=7)))
    key = jax.random.PRNGKey(2)
    _, (plain, aux) = _jit_loss(params, b, key, cfg)
    _, (none, _) = _jit_loss(params, {**b, "pose_free": jnp.zeros(4, bool)}, key, cfg)
    assert set(none) == set(plain) and {"rot", "trans", "point", "contact"} <= set(plain)
    for k in plain:
        np.testing.assert_allclose(float(none[k]), float(plain[k]), rtol=1e-6, err_msg=k)
    free = np.array([True, False, True, False])
    _, (some, aux2) = _jit_loss(params, {**b, "pose_free": jnp.asarray(free)}, key, cfg)
    mask = np.asarray(b["mask"], bool)
    R, Rg = np.asarray(aux["rot"], np.float64), np.asarray(b["rot"], np.float64)
    t, tg = np.asarray(aux["trans"], np.float64), np.asarray(b["trans"], np.float64)
    geo, sq = [], []
    for i in range(4):
        m = mask[i]
        Q = _scipy_best_turn(R[i][m], t[i][m], Rg[i][m], tg[i][m]) if free[i] else np.eye(3)
        Ri, ti = Q @ R[i][m], t[i][m] @ Q.T
        cos = (np.trace(np.swapaxes(Ri, -1, -2) @ Rg[i][m], axis1=-2, axis2=-1) - 1) / 2
        geo.extend(np.arccos(np.clip(cos, -1, 1)))
        sq.extend(np.sum((ti - tg[i][m]) ** 2, -1))
    np.testing.assert_allclose(float(some["rot"]), np.mean(geo), atol=1e-3)
    np.testing.assert_allclose(float(some["trans"]), np.mean(sq), rtol=1e-3, atol=1e-6)
    assert float(some["rot"]) < float(plain["rot"])  # the turn only brings flagged objects closer
    np.testing.assert_allclose(float(some["contact"]), float(plain["contact"]), rtol=1e-6)


def test_batch_source_marks_the_shapes_with_no_canonical_pose():
    """The families (canonical pose "none") are pose-free, the categories are not; a source
    over categories alone adds no ``pose_free`` key, so such runs compile what they did."""
    from jax_assembly.train.data import DatasetBatchSource, pose_free_categories
    assert pose_free_categories(("Blob", "Box", "Joined", "Mug")) == ("Blob", "Joined")

    class Stub:
        name = "stub"

        def __init__(self, cats):
            self.cats = np.asarray(cats)
            self.categories = sorted(set(cats))

        def __len__(self):
            return len(self.cats)

        def batches(self, batch_size, epoch, drop_last=True, start=0, prefetch=0):
            for i in range(start, len(self) // batch_size):
                yield {"category": self.cats[i * batch_size:(i + 1) * batch_size]}

    batch = next(DatasetBatchSource(Stub(["Blob", "Box", "Shell", "Mug"]), 4).iterate(0))
    np.testing.assert_array_equal(batch["pose_free"], [True, False, True, False])
    assert "pose_free" not in next(DatasetBatchSource(Stub(["Bowl", "Box"]), 2).iterate(0))
