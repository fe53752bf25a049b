"""Test-wide settings: CPU only, and JAX's persistent compilation cache shared across runs."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
import cpjax  # noqa: E402,F401  (sets the CPU XLA flags before JAX starts)
from cpjax._cache import enable_compile_cache  # noqa: E402

enable_compile_cache()
