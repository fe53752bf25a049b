"""JAX's persistent compilation cache, shared by the command line and the tests."""

import os


def enable_compile_cache() -> str:
    """Turn on JAX's on-disk compilation cache (CPJAX_JAX_CACHE, default ~/.cache/cpjax/jax).

    MJX programs take tens of seconds to compile on a small CPU; the cache makes every run
    after the first start in seconds.
    """
    import jax

    path = os.environ.get("CPJAX_JAX_CACHE", os.path.expanduser("~/.cache/cpjax/jax"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
