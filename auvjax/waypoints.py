"""Waypoint files: a user's own path as a CSV of timed positions (NumPy only, so CLIs check it before JAX).

The file has a header row and the columns ``t,x,y,z`` (s, m; inertial ENU frame, z up, as eq. (64)-(65)).
``trajectories.from_waypoints`` turns it into a ``Trajectory``: the position is interpolated linearly
in time between waypoints (a polyline, as the paper's raster scan (64) is) and continues along the last
segment past the last waypoint (the MPC's horizon previews N T beyond the end). Linear, not a cubic
spline: a survey path is straight legs between corners, a spline would overshoot at every corner (out of
the survey area, possibly above the surface), and the reference speed is constant on each leg, so
``max_speed`` is the exact peak speed the MPC is asked for, to compare with its velocity limits.
"""

from __future__ import annotations

import csv
import math
import os
from typing import NamedTuple

COLUMNS = ("t", "x", "y", "z")
MAX_ROWS = 1_000_000


class WaypointFileError(ValueError):
    """A waypoint file that cannot be used; the message names the file, the row or column and the problem."""


class Waypoints(NamedTuple):
    t: tuple[float, ...]  # s, strictly increasing, t[0] = 0
    p: tuple[tuple[float, float, float], ...]  # m, ENU position at each t

    @property
    def duration(self) -> float:
        return self.t[-1]


def read(path: str) -> Waypoints:
    """The waypoints of a CSV file with the header ``t,x,y,z``.

    Raises:
        WaypointFileError: unreadable file, other columns, a value that is not a finite number, fewer
            than two rows, a first time other than 0, or times that do not increase strictly.
    """
    where = os.path.basename(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise WaypointFileError(f"{where}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise WaypointFileError(f"{where}: not a text CSV file") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise WaypointFileError(f"{where}: empty; expected a header t,x,y,z and at least two rows")
    header = tuple(c.strip() for c in rows[0])
    if header != COLUMNS:
        raise WaypointFileError(f"{where}: columns must be {','.join(COLUMNS)} (s, m, ENU), got {','.join(header)}")
    body = rows[1:]
    if len(body) < 2:
        raise WaypointFileError(f"{where}: needs at least two waypoints, got {len(body)}")
    if len(body) > MAX_ROWS:
        raise WaypointFileError(f"{where}: at most {MAX_ROWS} waypoints, got {len(body)}")
    t, p = [], []
    for i, r in enumerate(body, start=2):
        if len(r) != 4:
            raise WaypointFileError(f"{where}: row {i} has {len(r)} values, expected 4 (t,x,y,z)")
        vals = []
        for name, c in zip(COLUMNS, r):
            try:
                x = float(c)
            except ValueError:
                x = math.nan
            if not math.isfinite(x):
                raise WaypointFileError(f"{where}: row {i}, column {name}: must be a finite number, got {c.strip()!r}")
            vals.append(x)
        t.append(vals[0])
        p.append(tuple(vals[1:]))
    if t[0] != 0.0:
        raise WaypointFileError(f"{where}: the first time must be 0 (the run starts at t = 0), got {t[0]!r}")
    for i in range(1, len(t)):
        if not t[i] > t[i - 1]:
            raise WaypointFileError(f"{where}: times must increase strictly; row {i + 2} has t = {t[i]!r} after "
                                    f"{t[i - 1]!r}")
    return Waypoints(tuple(t), tuple(p))


def max_speed(w: Waypoints) -> float:
    """The largest reference speed along the path (m/s): the peak of the linear interpolation."""
    return max(math.dist(w.p[i + 1], w.p[i]) / (w.t[i + 1] - w.t[i]) for i in range(len(w.t) - 1))


def is_file(name: str) -> bool:
    """Whether a --trajectory value names a waypoint file (rather than a built-in path)."""
    return name.lower().endswith(".csv")
