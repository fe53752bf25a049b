"""cpjax: Cortical Policy in pure JAX, with batched MuJoCo MJX rollouts for data and evaluation."""

import importlib.util as _util
import os as _os


def _has_gpu_plugin() -> bool:
    for name in ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin"):
        try:
            if _util.find_spec(name) is not None:
                return True
        except (ImportError, ValueError):
            pass
    return False


# XLA's default CPU pipeline runs MJX's many small, unrolled ops about 5x slower than its
# level-1 backend optimisation (measured here: 74 vs 357 mjx.step/s for our scene, 2 cores).
# Only a CPU-only install gets it: the flag is process-wide and must not touch GPU builds,
# and it must be set before JAX starts a backend, so it lives here, at package import.
if not _has_gpu_plugin() and "xla_backend_optimization_level" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()

__version__ = "0.1.0"
