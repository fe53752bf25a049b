"""Data parallelism on forced CPU devices: 1, 2, 4 and 8 devices follow one loss trajectory
for the same global batch and seed, the evaluation sweep split over devices gives what one
device gives, and two processes joined through jax.distributed on the loopback address agree
on a psum over all their devices."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent

DEVICES = r"""
import dataclasses, json, sys
sys.path.insert(0, sys.argv[1])
import jax, numpy as np
from cpjax._cache import enable_compile_cache
enable_compile_cache()  # as the tests' own process: a second run starts from the cache
import test_train as t
from cpjax.train import data, evaluate
from cpjax.sim.tasks import vocabulary
from cpjax.train.distributed import make_mesh, replicate
from cpjax.train.state import init_state
from cpjax.train.step import make_train_step
cfg = t.tiny_config(batch=8)
path = t.write_demos(sys.argv[2])
samples, index = data.load_samples(path, cfg.train.task_list, cfg.net.text_len, cfg.net.text_vocab, vocabulary())
out = {"devices": jax.device_count(), "train": {}, "eval": {}}
for n in (1, 2, 4, 8):
    mesh = make_mesh(jax.devices()[:n])
    state = replicate(init_state(cfg), mesh)
    step = make_train_step(cfg, mesh, state.params)
    s, idx = replicate(samples, mesh), replicate(index, mesh)
    losses = []
    for _ in range(3):
        state, m = step(state, s, idx)
        losses.append(float(m["total"]))
    out["train"][n] = {"loss": losses, "w": float(np.asarray(jax.tree.leaves(state.params)[0]).sum())}
ecfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, max_steps=2))
params = init_state(cfg).params
for n in (1, 2):
    r, _ = evaluate.evaluate(params, ecfg, ("push_buttons",), 3, 1, mesh=make_mesh(jax.devices()[:n]))
    out["eval"][n] = {k: r["push_buttons"][k] for k in ("per_seed", "mean_steps", "failed_actions")}
print(json.dumps(out))
"""

PSUM = r"""
import json, sys
import jax, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
from cpjax.train import distributed
from cpjax.train.distributed import make_mesh, replicate
distributed.initialize(sys.argv[1], 2, int(sys.argv[2]))
mesh = make_mesh()  # every device of both processes
x = distributed.global_array(np.arange(1, jax.device_count() + 1, dtype=np.float32), NamedSharding(mesh, P("data")))
total = jax.jit(lambda x: x.sum(), out_shardings=NamedSharding(mesh, P()))(x)
w = replicate({"w": np.full(3, 2.0, np.float32)}, mesh)["w"]
print(json.dumps({"process": jax.process_index(), "processes": jax.process_count(), "devices": jax.device_count(),
                  "local": jax.local_device_count(), "psum": float(distributed.local_value(total)),
                  "replicated": distributed.local_value(w).tolist()}))
"""


def _env(n_devices: int) -> dict:
    return dict(os.environ, JAX_PLATFORMS="cpu",
                XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n_devices}")


@pytest.fixture(scope="module")
def devices_run(tmp_path_factory) -> dict:
    out = subprocess.run([sys.executable, "-c", DEVICES, str(HERE), str(tmp_path_factory.mktemp("dp") / "demos")],
                         env=_env(8), capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_1_2_4_8_devices_follow_one_loss_trajectory(devices_run):
    assert devices_run["devices"] == 8
    ref = devices_run["train"]["1"]
    assert len({round(x, 5) for x in ref["loss"]}) == 3  # the parameters move: three different losses
    for n in ("2", "4", "8"):
        got = devices_run["train"][n]
        # Same key and global batch; only the order of the cross-device sums differs, so the
        # trajectories agree to float32 rounding (relative 1e-4 over 3 steps).
        for a, b in zip(ref["loss"], got["loss"]):
            assert abs(a - b) <= 1e-4 * max(1.0, abs(a)), (n, ref["loss"], got["loss"])
        assert abs(ref["w"] - got["w"]) <= 1e-4 * max(1.0, abs(ref["w"])), (n, ref["w"], got["w"])


def test_evaluation_split_over_devices_equals_one_device(devices_run):
    # 3 episodes over 2 devices: padded to 4 (2 a device), the padding dropped again.
    one, two = devices_run["eval"]["1"], devices_run["eval"]["2"]
    assert one == two


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_agree_on_a_psum():
    addr = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, "-c", PSUM, addr, str(i)], env=_env(2), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr[-3000:]
        outs.append(json.loads(stdout.strip().splitlines()[-1]))
    assert sorted(o["process"] for o in outs) == [0, 1]
    for o in outs:
        # 2 processes x 2 devices: the sum 1 + 2 + 3 + 4 needs every process's shard.
        assert (o["processes"], o["devices"], o["local"]) == (2, 4, 2)
        assert o["psum"] == 10.0 and o["replicated"] == [2.0, 2.0, 2.0]
