"""Scale-out: a multi-host run of monte_carlo.py over jax.distributed (identical output tables) and a
wide vmap on two host devices. In subprocesses: the device count must be fixed before JAX starts, and
two processes are two hosts. (Seeds sharded over devices give the one-device rows bit for bit:
tests/test_montecarlo.py::test_cli_rows_do_not_depend_on_batch_size_or_chunk.)"""

import os
import socket
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the settings of the other kinematic 12-step CLI tests: one compiled program through the suite's JAX cache
TINY = ["--seeds", "4", "--steps", "12", "--batch-size", "1", "--check", "2", "--no-figures", "--quiet",
        "--plant", "kinematic", "--param-error", "none"]

def _env(**extra):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.update(extra)
    return env


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_write_what_one_process_writes(tmp_path):
    """The single-process run first, then the two processes; their programs come through the suite's
    persistent JAX cache (tests/conftest.py) where another test compiled them."""
    script = os.path.join(ROOT, "experiments", "monte_carlo.py")
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    env = _env()
    single = subprocess.run([sys.executable, script, *TINY, "--out", one], capture_output=True, text=True,
                            timeout=600, env=env)
    assert single.returncode == 0, single.stderr[-2000:]
    coord = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, script, *TINY, "--out", two, "--coordinator", coord,
                               "--num-processes", "2", "--process-id", str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    for name in ("per_seed.csv", "summary.csv"):
        with open(os.path.join(one, name), "rb") as f1, open(os.path.join(two, name), "rb") as f2:
            assert f1.read() == f2.read(), name
    assert not os.path.exists(os.path.join(two, "batches"))  # process 0 finished the run


WIDE = r"""
import jax, numpy as np, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from auvjax import qp
assert len(jax.local_devices()) == 2
rng = np.random.default_rng(0)
n, m, S = 20, 15, 64
A = rng.normal(size=(S, n, n))
q = qp.QP(jnp.asarray(A @ A.transpose(0, 2, 1) + 0.1 * np.eye(n)), jnp.asarray(5 * rng.normal(size=(S, n))),
          jnp.asarray(rng.normal(size=(S, m, n))), jnp.full((S, m), -0.5), jnp.full((S, m), 0.5),
          jnp.full((S, n), -0.5), jnp.full((S, n), 0.5))
mesh = jax.sharding.Mesh(np.asarray(jax.local_devices()), ("s",))
spec = jax.sharding.PartitionSpec("s")
solve = jax.vmap(lambda p: qp.solve(p).x)
x2 = jax.jit(jax.shard_map(solve, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))(q)
assert np.allclose(np.asarray(jax.jit(solve)(q)), np.asarray(x2), rtol=0, atol=1e-12)
print("ok")
"""


def test_wide_vmap_on_two_host_devices_does_not_deadlock():
    """32 QPs vmapped on each of 2 host devices. With LAPACK's batched factorisations and triangular
    solves (lu_factor, cho_factor, solve_triangular) this hung: the batched call splits over XLA's
    CPU pool from a pool thread while the other device holds the other thread. It takes about 13 s
    here; the timeout turns a hang into a failure."""
    r = subprocess.run([sys.executable, "-c", WIDE], capture_output=True, text=True, timeout=300,
                       env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
