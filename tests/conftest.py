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
