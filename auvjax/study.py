"""A study as batches of runs: each batch loaded from the run store, or computed, checked and saved.

``run_batches`` is the one load-or-compute-check-save loop of the studies (``mcstudy.run_study``,
``robustness.run_margin``, ``sensitivity.evaluate``): a batch saved by an earlier, interrupted run of the
same options is loaded (``--resume``); any other is computed, its ProxSuite check runs in a worker thread while
the next batch computes, and it is saved once checked. No JAX here: ``compute`` brings it.
"""

from __future__ import annotations

import concurrent.futures
import sys
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

# Threads checking batches while the next JAX batch runs. The QP rebuild and NumPy's matmuls release the
# GIL, ProxSuite's solve does not, so a second thread overlaps one batch's rebuild with another's solves;
# worker processes gained nothing over it (docs/performance.md)
CHECK_THREADS = 2
MAX_PENDING_CHECKS = CHECK_THREADS + 1  # batches in or waiting for the check: memory bounded by the batch


class Batch(NamedTuple):
    """One batch of a study: its run-store key, its seeds (padded to the batch shape) and how many are real."""

    key: int
    seeds: np.ndarray
    n: int


def run_batches(batches, compute: Callable, store, saved=(), valid: Callable | None = None,
                progress: Callable | None = None, decode: Callable | None = None) -> tuple[dict, int]:
    """The load-or-compute-check-save loop.

    Args:
        batches: the ``Batch`` es to run, in order.
        compute: ``compute(batch) -> (record, check)``: the batch's named record (a NamedTuple of NumPy
            arrays with ``seed``, the real seeds) and ``check``, None or a function of no arguments that
            returns the record with the ProxSuite check's arrays added (run in a worker thread, then saved).
        store: the run store (``runstore.RunStore`` or ``NoStore``): ``load(key)``, ``save(key, record)``.
        saved: the keys the store holds from an earlier run of the same options (empty: compute all).
        valid: ``valid(record, batch)``, an extra test a loaded batch must pass (e.g. a field an older
            format lacks, or the design points it ran).
        progress: called with each batch's number of real seeds.
        decode: the record of a loaded batch's arrays (``runstore.unflatten``).

    Returns:
        ({key: record}, the number of batches loaded instead of computed).
    """
    done, n_loaded, pending = {}, 0, []
    saved = set(saved)
    with concurrent.futures.ThreadPoolExecutor(max_workers=CHECK_THREADS) as pool:
        for bt in batches:
            if bt.key in saved:
                b = store.load(bt.key)
                if b is not None and decode is not None:
                    b = decode(b)
                if (b is not None and np.array_equal(getattr(b, "seed", None), bt.seeds[:bt.n])
                        and (valid is None or valid(b, bt))):
                    done[bt.key], n_loaded = b, n_loaded + 1
                    if progress:
                        progress(bt.n)
                    continue
                print(f"warning: saved batch {bt.key} unreadable or not this run's, computing it again",
                      file=sys.stderr)
            b, check = compute(bt)
            done[bt.key] = b
            if check is None:
                store.save(bt.key, b)
            else:
                if len(pending) >= MAX_PENDING_CHECKS:  # the check sets the pace
                    pending.pop(0).result()
                pending.append(pool.submit(_check_and_save, store, bt.key, done, check))
            if progress:
                progress(bt.n)
        for fut in pending:
            fut.result()
    return done, n_loaded


def _check_and_save(store, key, done, check):
    b = check()
    done[key] = b
    store.save(key, b)
