"""The geometric stages of assembly (no learning): rigid fits, ICP, the greedy pairwise assembly,
and the matching pipeline (matches -> pairwise hypotheses -> global solve). The network
(:mod:`jax_assembly.model`) calls them; they never import it."""
