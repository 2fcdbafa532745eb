"""A/B of the frame-averaged EdgeConv: gather then max (autodiff: an [N, k, C] scatter in the
backward) against graph.neighbor_max (one [N, C] scatter). Same process, interleaved calls.

    python scripts/neighbor_max_ab.py > docs/results/bench/neighbor_max_ab.json
"""
import time, json
import jax, jax.numpy as jnp, numpy as np
import jax_assembly as ja
from jax_assembly import presets
from jax_assembly.model import encoder as E
from jax_assembly.train.objective import generator_loss
from jax_assembly._jit import compiler_options
from scipy.spatial.transform import Rotation
opts = compiler_options()
cfg = presets.get("mating")
B, P, N = 8, 2, 256
rng = np.random.default_rng(0)
pts = jnp.asarray(rng.normal(size=(B, P, N, 3)) * [0.3, 0.2, 0.1], jnp.float32)
rot = jnp.asarray(Rotation.random(B * P, random_state=0).as_matrix().reshape(B, P, 3, 3), jnp.float32)
batch = {"points": pts, "mask": jnp.ones((B, P), bool), "rot": rot, "trans": jnp.zeros((B, P, 3))}
params = ja.init_params(jax.random.PRNGKey(0), cfg)["gen"]
key = jax.random.PRNGKey(1)
def old_edge(p, h, idx):
    y = E._dense(h, p["nbr"]["w"]); z = E._dense(h, p["ctr"]["w"]) + p["ctr"]["b"]
    e = jax.nn.leaky_relu(jnp.take(y, idx, axis=0) + (z - y)[:, None], 0.2)
    return E._layer_norm(jnp.max(e, axis=1), p["ln"])
new_edge = E._fa_edge_apply
def build():
    loss = lambda g: generator_loss({"gen": g, "disc": {}}, batch, key, cfg)[0]
    return jax.jit(loss, compiler_options=opts), jax.jit(jax.grad(loss), compiler_options=opts)
fns = {}
for name, fn in (("gather_then_max", old_edge), ("neighbor_max", new_edge)):
    E._fa_edge_apply = fn
    f, g = build(); jax.block_until_ready(f(params)); jax.block_until_ready(g(params)); fns[name] = (f, g)
times = {n: {"fwd": [], "grad": []} for n in fns}
for rep in range(7):  # interleaved, so both see the same machine load
    for n, (f, g) in fns.items():
        t = time.perf_counter(); jax.block_until_ready(f(params)); times[n]["fwd"].append(time.perf_counter() - t)
        t = time.perf_counter(); jax.block_until_ready(g(params)); times[n]["grad"].append(time.perf_counter() - t)
out = {n: {k: round(1000 * float(np.median(v)), 1) for k, v in d.items()} for n, d in times.items()}
out["grad_speedup"] = round(out["gather_then_max"]["grad"] / out["neighbor_max"]["grad"], 2)
g0 = fns["gather_then_max"][1](params); g1 = fns["neighbor_max"][1](params)
out["max_grad_diff"] = float(max(jnp.max(jnp.abs(a - b)) for a, b in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(g1))))
out["setup"] = "generator loss of the mating recipe, 8 objects x 2 parts x 256 points, median of 7 interleaved calls, ms"
print(json.dumps(out))
