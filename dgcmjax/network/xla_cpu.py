"""XLA compiler options that make this project's convolution-heavy programs faster on CPU.

XLA's CPU backend hands some operations to YNNPACK; which ones is the debug option
``xla_cpu_experimental_ynn_fusion_type``. Its default includes single convolutions, which run
slower there than in XLA's own kernels; keeping YNNPACK to dots and reductions
(:data:`YNN_FUSIONS`) makes the training step faster (``python -m dgcmjax.commands.bench_train``
reports both in one process; figures in docs/performance.md).

The option is experimental: :func:`compiler_options` first compiles a trivial program with it
and, when this jaxlib does not take it, returns no options (XLA's defaults) and says so in the
log. Other backends get no options.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

YNN_FUSIONS = "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"
OPTION = "xla_cpu_experimental_ynn_fusion_type"

log = logging.getLogger(__name__)


@functools.cache
def compiler_options() -> dict[str, str]:
    """``{OPTION: YNN_FUSIONS}`` on a CPU backend whose XLA accepts it, else ``{}``."""
    if jax.default_backend() != "cpu":
        return {}
    options = {OPTION: YNN_FUSIONS}
    try:
        jax.jit(lambda x: x + 1, compiler_options=options)(jnp.zeros(1)).block_until_ready()
    except (jax.errors.JaxRuntimeError, ValueError, TypeError) as err:
        log.warning("XLA does not take %s=%s (%s); using its defaults", OPTION, YNN_FUSIONS, err)
        return {}
    return options


def jit(fn: Callable, *, cpu_tuned: bool = True, **kwargs: Any) -> Callable:
    """``jax.jit(fn, **kwargs)`` compiled with :func:`compiler_options` (when ``cpu_tuned``)."""
    options = compiler_options() if cpu_tuned else {}
    return jax.jit(fn, compiler_options=options or None, **kwargs)
