"""Same run, same curve: the committed 50-step comparison with the release, kept from rotting.

``scripts/release/same_curve.py`` trains the release's ``VNNModel`` (torch) and this project's
``release.vnn_train_step`` (jax, ``optax.adam``) from the same weights on the same batches and
writes ``docs/results/release/same_curve.json``. No torch here: the tests check that the JSON
agrees with its own rule (its differences and tolerances recomputed from its curves, every step
within them), and rerun the first steps of the jax side in float64 from the fixture
``tests/data/release_same_curve.npz`` (the initial weights and the first batches): they must
reproduce the stored jax curve and the release's own curve within the float64 tolerance, which
a learning rate 0.1 % off or Adam's epsilon at 1e-6 exceeds by orders of magnitude
(``test_the_rerun_fails_on_a_broken_step``).
"""
from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jax_assembly import release

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "docs", "results", "release", "same_curve.json")
FIXTURE = os.path.join(ROOT, "tests", "data", "release_same_curve.npz")
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@functools.lru_cache(maxsize=1)
def _results():
    with open(RESULTS) as f:
        return json.load(f)


@functools.lru_cache(maxsize=1)
def _fixture():
    z = np.load(FIXTURE)
    return {k: z[k] for k in z.files}, json.loads(str(z["meta"]))


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b) / np.abs(b)


# ----------------------------------------------------------------------------- the JSON
def test_results_agree_with_their_own_rule():
    r = _results()
    steps, safety = r["setup"]["steps"], 2.0
    assert steps == 50 and set(r["runs"]) == {f"lr={lr:g}" for lr in r["setup"]["learning_rates"]}
    reorders = [f"reordered{i}" for i in range(1, r["setup"]["reorderings"] + 1)]
    assert reorders and f"{safety:g} * max(spread[:s+1])" in r["tolerance_rule"]["tolerance"]
    for name, run in r["runs"].items():
        c, d = {k: np.asarray(v) for k, v in run["curves"].items()}, run["rel_diff"]
        assert all(len(v) == steps and np.all(np.isfinite(v)) for v in c.values()), name
        # the spreads: float64 = each side against itself on reordered batches; float32 = float32 against float64
        s64 = np.max([_rel(c[f"{side}64_{v}"], c[f"{side}64"]) for side in ("torch", "jax") for v in reorders], axis=0)
        s32 = np.max([_rel(c[f"{side}32"], c[f"{side}64"]) for side in ("torch", "jax")], axis=0)
        for dt, spread in (("float64", s64), ("float32", s32)):
            np.testing.assert_allclose(run["spread"][dt], spread, rtol=1e-12, err_msg=f"{name} {dt} spread")
            floor = 64 * float(np.finfo(dt).eps)
            tol = np.maximum(safety * np.maximum.accumulate(spread), floor)
            np.testing.assert_allclose(run["tolerance"][dt], tol, rtol=1e-12, err_msg=f"{name} {dt} tolerance")
            n = dt[-2:]
            for v in (["plain"] + reorders) if dt == "float64" else ["plain"]:
                key = f"jax{n}_vs_torch{n}" + ("" if v == "plain" else f"_{v}")
                suffix = "" if v == "plain" else f"_{v}"
                cross = _rel(c[f"jax{n}{suffix}"], c[f"torch{n}{suffix}"])
                np.testing.assert_allclose(d[key], cross, rtol=1e-12, err_msg=f"{name} {key}")
                assert np.all(cross <= tol), f"{name} {key}: {np.max(cross / tol):.2f} of the tolerance"
        assert run["passed"]
    assert r["passed"]
    # the release's first 50 steps (lr 1e-5): the float64 curves agree to better than 1e-6 throughout
    assert max(r["runs"]["lr=1e-05"]["rel_diff"]["jax64_vs_torch64"]) < 1e-6


def test_fixture_is_the_results_fixture():
    arrays, meta = _fixture()
    r = _results()
    assert os.path.getsize(FIXTURE) < 1_000_000
    assert r["fixture"] == "tests/data/release_same_curve.npz" and meta["steps"] == r["fixture_steps"]
    assert meta["k"] == r["setup"]["n_knn"] and meta["adam_eps"] == r["setup"]["adam_eps"]
    assert arrays["batch.points"].shape == (meta["steps"], r["setup"]["objects_per_batch"], r["setup"]["max_parts"],
                                            r["setup"]["points"], 3)


# ----------------------------------------------------------------------------- the rerun
@functools.lru_cache(maxsize=1)
def _step():
    """The jitted float64 step (one compilation: every hyper-parameter lives in the state)."""
    arrays, meta = _fixture()
    opt = optax.inject_hyperparams(optax.adam)(learning_rate=1e-3, b1=meta["betas"][0], b2=meta["betas"][1],
                                               eps=meta["adam_eps"])
    return opt, jax.jit(release.vnn_train_step(opt, meta["k"]), compiler_options=FAST_COMPILE)


def _rerun(lr, eps=None, steps=None):
    """The float64 losses of the fixture's first ``steps`` (all it holds) at ``lr`` (and Adam's ``eps``)."""
    arrays, meta = _fixture()
    init = {k[len("init."):]: (v.astype(np.float32) if v.dtype == np.float16 else v)
            for k, v in arrays.items() if k.startswith("init.")}
    with jax.enable_x64(True):
        opt, step = _step()
        params, stats = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), release.from_release_vnn(init))
        state = opt.init(params)
        state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float64)
        state.hyperparams["eps"] = jnp.asarray(meta["adam_eps"] if eps is None else eps, jnp.float64)
        losses = []
        for s in range(meta["steps"] if steps is None else steps):
            batch = tuple(jnp.asarray(arrays[f"batch.{k}"][s], jnp.float64 if k != "valid" else jnp.float32)
                          for k in ("points", "valid", "rot", "trans"))
            params, stats, state, (loss, _, _) = step(params, stats, state, batch)
            assert loss.dtype == jnp.float64
            losses.append(float(loss))
    return np.array(losses)


@pytest.mark.parametrize("lr", [1e-5, 1e-3])
def test_first_steps_reproduce_the_curves(lr):
    run = _results()["runs"][f"lr={lr:g}"]
    got = _rerun(lr)
    n = len(got)
    tol = np.asarray(run["tolerance"]["float64"][:n])
    for which in ("jax64", "torch64"):
        err = _rel(got, run["curves"][which][:n])
        assert np.all(err <= tol), f"lr {lr:g}, against the stored {which} curve: {err} > {tol}"


def test_the_rerun_fails_on_a_broken_step():
    """The float64 tolerance of the first steps is sharp: a learning rate 0.1 % off, or Adam's
    epsilon at 1e-6, leaves it at the first update (step 1)."""
    run = _results()["runs"]["lr=0.001"]
    tol = np.asarray(run["tolerance"]["float64"][:2])
    want = run["curves"]["torch64"][:2]
    for broken in (dict(lr=1.001e-3), dict(lr=1e-3, eps=1e-6)):
        err = _rel(_rerun(**broken, steps=2), want)
        assert err[0] <= tol[0], broken            # step 0: before any update
        assert err[1] > 100 * tol[1], (broken, err[1], tol[1])
