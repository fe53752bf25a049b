"""Test-wide settings: CPU only, and JAX's persistent compilation cache shared across runs."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
import cpjax  # noqa: E402,F401  (sets the CPU XLA flags before JAX starts)
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ.get("CPJAX_JAX_CACHE", os.path.expanduser("~/.cache/cpjax/jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
