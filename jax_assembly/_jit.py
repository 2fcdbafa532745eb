"""``jit``: ``jax.jit`` plus XLA:CPU options measured to matter for this model.

On the CPU backend, XLA (jax 0.10) hands element-wise and reduction fusions to
YNNPACK by default; for the many small-channel vector-neuron tensors those
kernels are several times slower than XLA's own loops (measured: a forward
pass of 8 parts x 512 points takes 519 ms by default, 163 ms with YNNPACK kept
to matrix products). The option is experimental, so it is probed once and
silently dropped if this XLA build does not know it; other backends get no
options.
"""
from __future__ import annotations

import functools

import jax

__all__ = ["jit", "compiler_options"]

_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


@functools.lru_cache(maxsize=None)
def _probe(backend: str):
    if backend != "cpu":
        return None
    try:
        jax.jit(lambda x: x + 1, compiler_options=_CPU_OPTIONS).lower(1.0).compile()
        return dict(_CPU_OPTIONS)
    except Exception:  # option unknown to this XLA build
        return None


def compiler_options():
    """The options :func:`jit` adds for the current default backend (or None)."""
    return _probe(jax.default_backend())


def jit(fn=None, **kwargs):
    """``jax.jit(fn, **kwargs)`` with :func:`compiler_options` (usable as a decorator).

    The backend is looked up at the first call, not at decoration time, so importing
    a module that defines jitted functions does not initialise jax's backends.
    """
    if fn is None:
        return functools.partial(jit, **kwargs)
    cache = {}

    def compiled():
        if "f" not in cache:
            opts = compiler_options()
            cache["f"] = jax.jit(fn, compiler_options=opts, **kwargs) if opts else jax.jit(fn, **kwargs)
        return cache["f"]

    def nested():  # inside the caller's jit / vmap: options belong to the outermost jit
        if "plain" not in cache:
            cache["plain"] = jax.jit(fn, **kwargs)
        return cache["plain"]

    @functools.wraps(fn)
    def wrapper(*args, **kw):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kw)))
        return (nested() if traced else compiled())(*args, **kw)

    wrapper.lower = lambda *a, **k: compiled().lower(*a, **k)
    return wrapper
