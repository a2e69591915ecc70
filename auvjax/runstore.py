"""Batch persistence for long runs: what identifies a run, and one file per completed batch.

An output folder of a resumable run holds

- ``run.json``: ``{"tool": ..., "options": {...}, "format": 1}``, written before the first batch;
  the options are those that define the results (all but ``OUTPUT_ONLY``), so ``--resume`` and a
  rerun into the same folder can be compared with the run that is there (``read_identity``; the
  scripts compare through ``cli.check_out``);
- ``batches/batch_<first seed>.npz``: everything the final tables need from one batch
  (per-seed values, histogram counts, ProxSuite check errors), written atomically through
  ``io.write_npz`` as soon as the batch, including its check, is complete.

A resumed run loads the saved batches, computes the missing ones, and assembles its outputs
from the same arrays an uninterrupted run holds in memory, so the final tables are identical
byte for byte. Once the final outputs are written, ``finish`` removes ``batches/``.
Timings and dates never go into batch files (they belong in ``config.json``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import zipfile

import numpy as np

from auvjax import io

RUN_FILE = "run.json"
LEGACY_CONFIG = "config.json"  # runs written before run.json: their options are in config.json
BATCH_DIR = "batches"
FORMAT = 1
_BATCH_RE = re.compile(r"^batch_(\d+)\.npz$")

# Options that say where and how outputs are shown, or how the work is spread over processes
# (each process of a multi-process run has its own --process-id), not what is computed: they are
# not part of a run's identity.
OUTPUT_ONLY = ("out", "quiet", "overwrite", "resume", "no_figures", "save_traces", "coordinator", "num_processes",
               "process_id", "cpu_devices", "config")


def read_identity(folder: str) -> dict | None:
    """The stored identity of the run in ``folder`` ({"tool", "options"}), or None if it holds none.

    A folder with a ``config.json`` but no ``run.json`` (a run of an older version) is identified by
    the options in ``config.json``; an unreadable file gives ``{"options": None}`` (an unknown run).
    """
    for name, tool_key in ((RUN_FILE, "tool"), (LEGACY_CONFIG, None)):
        p = os.path.join(folder, name)
        if not os.path.isfile(p):
            continue
        try:
            with open(p) as fh:
                d = json.load(fh)
        except (OSError, ValueError):
            return {"tool": None, "options": None}
        if not isinstance(d, dict):
            return {"tool": None, "options": None}
        opts = d.get("options")
        if tool_key is None and isinstance(opts, dict):
            opts = {k: v for k, v in opts.items() if k not in OUTPUT_ONLY}
        return {"tool": d.get(tool_key) if tool_key else None, "options": opts}
    return None


class RunStore:
    """The batch files of one output folder (see the module docstring)."""

    def __init__(self, folder: str):
        self.folder = folder
        self.batch_dir = os.path.join(folder, BATCH_DIR)

    @classmethod
    def open(cls, folder: str, tool: str, options: dict, outputs=(), resume: bool = False) -> RunStore:
        """Create ``folder`` and record the run's identity. A fresh start (``resume=False``) first
        removes the saved batches; ``outputs`` (file names) are removed too (pass the tool's outputs
        when ``--overwrite`` replaces a run of other options, so none of its files stay behind)."""
        store = cls(folder)
        os.makedirs(folder, exist_ok=True)
        io.remove_stale_temps(folder)
        if os.path.isdir(store.batch_dir):
            io.remove_stale_temps(store.batch_dir)
        if not resume:
            shutil.rmtree(store.batch_dir, ignore_errors=True)
        for name in outputs:
            p = os.path.join(folder, name)
            if os.path.isfile(p):
                os.remove(p)
        io.write_json({"tool": tool, "options": options, "format": FORMAT}, os.path.join(folder, RUN_FILE))
        return store

    def path(self, lo: int) -> str:
        return os.path.join(self.batch_dir, f"batch_{int(lo)}.npz")

    def completed(self) -> list[int]:
        """First seeds of the batches saved so far, ascending."""
        if not os.path.isdir(self.batch_dir):
            return []
        found = (_BATCH_RE.match(n) for n in os.listdir(self.batch_dir))
        return sorted(int(m.group(1)) for m in found if m)

    def save(self, lo: int, arrays) -> None:
        """Write batch ``lo``: a dict of arrays, or a named record (``flatten``)."""
        io.write_npz(self.path(lo), **(flatten(arrays) if hasattr(arrays, "_fields") else arrays))

    def load(self, lo: int) -> dict | None:
        """The arrays of batch ``lo``; None when it is missing or unreadable (then it is recomputed)."""
        try:
            with np.load(self.path(lo), allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            return None

    def finish(self, whole: bool = False) -> None:
        """The final outputs are written: the batch files are no longer needed (``whole``: nor the
        folder, a run store of its own beside the outputs)."""
        shutil.rmtree(self.folder if whole else self.batch_dir, ignore_errors=True)


def flatten(record, prefix: str = "") -> dict:
    """A named record (a NamedTuple of arrays, records nested) as {"field.subfield": array}; None fields
    are left out."""
    out = {}
    for name, value in zip(record._fields, record):
        if value is None:
            continue
        if hasattr(value, "_fields"):
            out.update(flatten(value, f"{prefix}{name}."))
        else:
            out[prefix + name] = np.asarray(value)
    return out


def unflatten(cls, arrays: dict, nested: dict | None = None, prefix: str = ""):
    """The ``cls`` record of ``flatten``'s arrays; ``nested`` maps a field's path to its record class
    ("result", "result.sensing"). A field with no array is None (an older file's missing field)."""
    nested = nested or {}
    values = {}
    for name in cls._fields:
        key = prefix + name
        if key in arrays:
            values[name] = arrays[key]
        elif key in nested and any(k.startswith(key + ".") for k in arrays):
            values[name] = unflatten(nested[key], arrays, nested, key + ".")
        else:
            values[name] = None
    return cls(**values)


class NoStore:
    """The store of a process that writes nothing (multi-host processes other than 0)."""

    def completed(self) -> list[int]:
        return []

    def save(self, lo: int, arrays) -> None:
        pass

    def finish(self, whole: bool = False) -> None:
        pass


def gather(done: dict[int, dict]) -> dict[int, dict]:
    """All processes' batches ({first seed: arrays}) on every process (jax.distributed).

    Each process's batches travel as one npz byte string through ``process_allgather`` (padded to
    the longest), so processes may hold different numbers of batches."""
    import io as _io

    from jax.experimental import multihost_utils

    buf = _io.BytesIO()
    np.savez(buf, **{f"{lo}/{k}": np.asarray(v) for lo, b in done.items() for k, v in b.items()})
    raw = np.frombuffer(buf.getvalue(), dtype=np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([raw.size], dtype=np.int64))).reshape(-1)
    padded = np.zeros(int(sizes.max()), dtype=np.uint8)
    padded[:raw.size] = raw
    every = np.asarray(multihost_utils.process_allgather(padded))
    out: dict[int, dict] = {}
    for p, size in enumerate(sizes):
        with np.load(_io.BytesIO(every[p, :size].tobytes()), allow_pickle=False) as z:
            for name in z.files:
                lo, key = name.split("/", 1)
                out.setdefault(int(lo), {})[key] = z[name]
    return out
