"""Per-task programs held a group at a time on the CPU (cpjax._compile, generate's groups)."""

import subprocess
import sys
from types import SimpleNamespace

import jax

from cpjax import _compile
from cpjax.sim import generate

# In a fresh process, so that jax.clear_caches() leaves this test process's compiled programs
# alone: a program's kernels are mapped into memory until it is released.
_RELEASE = """
import jax, jax.numpy as jnp
from cpjax import _compile
maps = lambda: sum(1 for _ in open("/proc/self/maps"))
def f(x):
    for _ in range(4):
        x = jnp.sin(x @ x.T) + jnp.cumsum(x, axis=0)
    return x
cache = {}
_compile.compile_missing(cache, {n: (lambda n=n: jax.jit(f).lower(jnp.ones((n, n)))) for n in (8, 16, 32)})
held = maps()
_compile.release(cache, [8, 16, 32])
print(held, maps(), len(cache))
"""


def test_release_gives_the_programs_memory_mappings_back():
    out = subprocess.run([sys.executable, "-c", _RELEASE], capture_output=True, text=True, check=True,
                         env={"JAX_PLATFORMS": "cpu", "PATH": ""})
    held, after, left = map(int, out.stdout.split())
    assert left == 0 and after < held, out.stdout


def test_demo_programs_come_a_group_at_a_time_on_the_cpu(monkeypatch):
    # Five tasks with room for two programs: groups of 2, 2 and 1, each group's programs
    # released once its tasks are done and before the next group compiles.
    assert jax.default_backend() == "cpu"
    log = []
    monkeypatch.setattr(_compile, "CPU_LIVE_PROGRAMS", 2)
    def demo_programs(group, sim, episodes):
        log.append(("compile", [t.name for t in group]))
        return [f"fn_{t.name}" for t in group]

    monkeypatch.setattr(generate, "demo_programs", demo_programs)
    monkeypatch.setattr(generate, "release", lambda cache, keys: log.append(("release", [k[0] for k in keys])))
    tasks = [SimpleNamespace(name=f"t{i}") for i in range(5)]
    sim = SimpleNamespace(batch=4)
    for group in generate.demo_program_groups(tasks, sim, 8):
        log.append(("run", [fn for _, fn in group]))
    assert log == [("compile", ["t0", "t1"]), ("run", ["fn_t0", "fn_t1"]), ("release", ["t0", "t1"]),
                   ("compile", ["t2", "t3"]), ("run", ["fn_t2", "fn_t3"]), ("release", ["t2", "t3"]),
                   ("compile", ["t4"]), ("run", ["fn_t4"]), ("release", ["t4"])]
    # Room for all of them: one group, nothing released (a second run reuses the programs).
    monkeypatch.setattr(_compile, "CPU_LIVE_PROGRAMS", 6)
    log.clear()
    assert [len(g) for g in generate.demo_program_groups(tasks, sim, 8)] == [5]
    assert [kind for kind, _ in log] == ["compile"]
    assert _compile.live_programs(18) == 6 and _compile.live_programs(3) == 3
