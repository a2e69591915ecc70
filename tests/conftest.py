"""Numerics for the whole suite: float64 on, rank promotion an error (catches (6,) vs (6, 1)); the
suite's compiler setting (``LEGACY_EMITTER``) and the fixture that undoes it (``shipped_compiler``)."""

import os
from importlib.metadata import version

import pytest

from auvjax import cli

USER_XLA_FLAGS = os.environ.get("XLA_FLAGS")  # what a CLI started by a user would see
# The suite (this process and the CLI subprocesses it starts, through the environment) compiles with
# XLA:CPU's legacy fusion emitter instead of its MLIR fusion emitters: about a fifth less compile time,
# which is most of the suite's time (docs/performance.md#the-test-suite). The numbers agree to rounding,
# not bit for bit (on the main job's 1,000 seeds, 135 rows differ, by at most 1e-13 m), so the CLIs keep
# XLA's default, and a test that compares a CLI's rows with the committed files byte for byte starts the
# CLI with ``shipped_compiler``. The bit-for-bit tests between two runs compare programs compiled alike.
# The flag is known to the jaxlib this project pins (constraints.txt); another jaxlib may reject it.
LEGACY_EMITTER = "--xla_cpu_use_fusion_emitters=false"
if version("jaxlib").startswith("0.10.") and "xla_cpu_use_fusion_emitters" not in (USER_XLA_FLAGS or ""):
    os.environ["XLA_FLAGS"] = f"{USER_XLA_FLAGS or ''} {LEGACY_EMITTER}".strip()

cli.fuse_small_loops()  # as the CLIs do (before the backend starts): the same bits, fewer dispatches

# One persistent compilation cache for the session's workers and the CLI subprocesses they start
# (inherited through the environment): a program compiled by one test is loaded by the next.
# Same executables, same bits; CI starts it empty in a fresh clone.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "jax"))
# every program, as the CLIs cache them (cli.compilation_cache; an in-process CLI run sets it too)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# Start the backend now: an in-process CLI run (cli.use_cpu_devices) then cannot change this process's
# device count; the suite's in-process code runs on one device, the CLI subprocesses on one per core.
jax.devices()


@pytest.fixture
def shipped_compiler(monkeypatch):
    """CLI subprocesses started in the test compile as they do for a user (XLA's default emitters and the
    CLIs' own flags); this process keeps its compiler. The persistent cache's keys read XLA_FLAGS when a
    program is compiled, so a test using this must compile nothing in this process."""
    if USER_XLA_FLAGS is None:
        monkeypatch.delenv("XLA_FLAGS", raising=False)
    else:
        monkeypatch.setenv("XLA_FLAGS", USER_XLA_FLAGS)
