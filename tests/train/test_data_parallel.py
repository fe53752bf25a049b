"""Data parallelism: the same train step on two (forced CPU) devices splits the batch over them
and computes what one device computes."""

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import jax, numpy as np
import test_train as t
from cpjax.train import data
from cpjax.train.step import init_state, make_mesh, make_train_step, replicate
cfg = t.tiny_config()
path = t.write_demos(sys.argv[2])
samples, index = data.load_samples(path, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab)
mesh = make_mesh()
state = replicate(init_state(cfg), mesh)
step = make_train_step(cfg, mesh, state.params)
state, m = step(state, replicate(samples, mesh), replicate(index, mesh))
leaf = jax.tree.leaves(state.params)[0]
print(json.dumps({"devices": mesh.size, "loss": float(m["total"]), "grad_norm": float(m["grad_norm"]),
                  "w": float(np.asarray(leaf).sum())}))
"""


def _run(n_devices: int, tmp: Path) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n_devices}")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(Path(__file__).parent), str(tmp / f"d{n_devices}")],
                         env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_two_devices_compute_what_one_does(tmp_path):
    one, two = _run(1, tmp_path), _run(2, tmp_path)
    assert one["devices"] == 1 and two["devices"] == 2
    # Same key, same batch; only the order of the cross-device reductions differs.
    for k in ("loss", "grad_norm", "w"):
        assert abs(one[k] - two[k]) <= 1e-4 * max(1.0, abs(one[k])), (k, one[k], two[k])
