"""Test-wide settings: CPU only, and JAX's persistent compilation cache shared across runs."""

import os

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
import cpjax  # noqa: E402,F401  (sets the CPU XLA flags before JAX starts)
from cpjax._cache import enable_compile_cache  # noqa: E402

enable_compile_cache()


# Scheduling over the xdist workers (pyproject: -n 2 --dist loadgroup). A module's tests share
# its module-scoped fixtures (compiled programs, a trained run), so they stay on one worker; the
# per-task tests split by task. The slowest groups go out first, so no worker is left with a
# long tail at the end.
FIRST = ("tests/train/test_end_to_end.py", "tests/train/test_data_parallel.py", "tests/train/test_train.py",
         "tests/sim/test_tasks.py")


@pytest.hookimpl(tryfirst=True)  # before xdist reads the group marks
def pytest_collection_modifyitems(config, items):
    def group(item):
        path = item.nodeid.split("::")[0]
        param = getattr(getattr(item, "callspec", None), "params", {}).get("task_env")
        return f"{path}[{param}]" if param else path

    for item in items:
        item.add_marker(pytest.mark.xdist_group(group(item)))
    rank = {p: i for i, p in enumerate(FIRST)}
    items.sort(key=lambda it: rank.get(it.nodeid.split("::")[0], len(FIRST)))


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """After each module, drop every in-memory compiled program (JAX's caches, the
    evaluation's and demo generation's `_PROGRAMS`): XLA's CPU backend maps each program's kernels into memory
    mappings of its own (cpjax/_compile.py), and a worker that keeps every module's programs
    for the whole session passes Linux's 65,530 (vm.max_map_count): XLA then aborts the worker
    ("Unable to allocate section memory"). A later module that needs a program again loads it
    from the persistent compilation cache."""
    yield
    import jax

    from cpjax.sim import generate
    from cpjax.train import evaluate

    evaluate._PROGRAMS.clear()
    generate._PROGRAMS.clear()
    jax.clear_caches()


@pytest.fixture(scope="session")
def record_all_demos(tmp_path_factory):
    """The root of a dataset of two push_buttons demos (seed 0) recorded with every camera
    along motions (cpu_tiny physics, sim.record_all, 48 x 48 cameras, batch 2). The egocentric
    and video tests read it (never write it), so a worker simulates it once for both."""
    import dataclasses

    from cpjax import config as cfglib
    from cpjax.train import data as tdata

    base = cfglib.preset("cpu_tiny").sim
    sim = dataclasses.replace(base, record_all=True, batch=2, scene=dataclasses.replace(base.scene, image_size=48))
    return tdata.ensure_demos(tmp_path_factory.mktemp("record_all") / "demos", ("push_buttons",), 2, 0, sim)
