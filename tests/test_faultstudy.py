"""The thruster-fault study's design and rows (``faultstudy``), without running a loop: the points of the
design, a row reduced by hand, the model-error spec, and a point's configuration."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binomtest

from auvjax import actuators, closedloop, faultstudy, montecarlo, params, thrusters

BLUE = thrusters.read_thrusters("bluerov2_heavy")


def test_points_cover_every_thruster_and_awareness_once():
    pts = faultstudy.points(["bluerov2_heavy", "falcon"], ["dob"], ["qp", "pinv"], [False, True],
                            {"bluerov2_heavy": 8, "falcon": 5}, [0.0, 0.3])
    # per (vehicle, allocation, error): "none" once, then each thruster with each awareness
    assert len(pts) == 2 * 2 * (1 + 2 * 8) + 2 * 2 * (1 + 2 * 5)
    assert len(set(pts)) == len(pts)
    assert all(not p.fault_aware for p in pts if p.failed_thruster < 0)
    assert {p.failed_thruster for p in pts if p.vehicle == "falcon"} == set(range(-1, 5))
    none_only = faultstudy.points(["falcon"], ["paper", "dob"], ["qp"], [False, True], {"falcon": 5}, [0.1],
                                  failed="none")
    assert [p.failed_thruster for p in none_only] == [-1, -1]


def test_point_row_by_hand():
    """8 seeds, 3 lost: the lost fraction, its Wilson interval by the formula (and inside the exact
    Clopper-Pearson interval, which is wider), the median error of the 5 kept seeds, the median shortfall over
    the seeds with one recorded (a diverged seed's NaN left out)."""
    lost = [False, True, False, False, True, False, True, False]
    cte = [0.5, 9.0, 0.7, 0.6, np.nan, 0.9, 8.0, 0.4]
    short = [10.0, 50.0, 12.0, 11.0, np.nan, 13.0, 40.0, 9.0]
    per_seed = pd.DataFrame(dict(lost=lost, cte_mean_m=cte, shortfall_max=short))
    pt = faultstudy.Point("bluerov2_heavy", "dob", "qp", True, 3, 0.2)
    row = faultstudy.point_row(pt, per_seed)
    assert list(row) == list(faultstudy.COLUMNS)
    assert row["n_seeds"] == 8 and row["lost_fraction"] == 3 / 8
    z2 = 1.959963984540054 ** 2
    centre, half = (3 + z2 / 2) / (8 + z2), 1.959963984540054 * math.sqrt(3 * 5 / 8 + z2 / 4) / (8 + z2)
    assert row["lost_ci95_low"] == pytest.approx(centre - half, rel=1e-6)
    assert row["lost_ci95_high"] == pytest.approx(centre + half, rel=1e-6)
    cp = binomtest(3, 8).proportion_ci(0.95, method="exact")
    assert row["lost_ci95_low"] > cp.low and row["lost_ci95_high"] < cp.high  # Wilson is the narrower
    assert row["cte_mean_median_m"] == 0.6  # median of 0.5, 0.7, 0.6, 0.9, 0.4
    assert row["shortfall_max_median"] == 12.0  # median of the 7 recorded
    assert (row["vehicle"], row["failed_thruster"], row["fault_aware"]) == ("bluerov2_heavy", 3, True)
    assert row["error"] == 0.2


def test_error_spec_is_hydrodynamic_at_the_size_and_rigid_body_at_two_percent():
    spec = dict(params.parse_param_error(faultstudy.error_spec(0.3)))
    hydro = params.ADDED_MASS + params.LINEAR_DAMPING + params.QUADRATIC_DAMPING
    assert {n for n, e in spec.items() if e == 0.3} == set(hydro)
    assert spec["m"] == spec["b"] == faultstudy.RIGID_BODY_ERROR == 0.02
    assert set(spec) == set(hydro) | {"m", "b"}  # centres of buoyancy exact


def test_configure_sets_the_points_fault_allocation_and_controller():
    sim = closedloop.SimConfig(plant="dynamic", actuators=actuators.Actuators(BLUE), n_steps=12)
    cfg = montecarlo.MCConfig(sim=sim)
    err = params.parse_param_error(faultstudy.error_spec(0.1))
    c = faultstudy.configure(cfg, faultstudy.Point("bluerov2_heavy", "paper", "pinv", True, 5, 0.1), err)
    f = c.sim.actuators.fault
    assert (f.kind, f.index, f.aware) == ("thruster", 5, True)
    assert c.sim.actuators.allocation == "pinv" and c.sim.controller.name == "paper" and c.param_error == err
    c0 = faultstudy.configure(cfg, faultstudy.Point("bluerov2_heavy", "dob", "qp", False, -1, 0.0), ())
    assert c0.sim.actuators.fault.kind == "none" and c0.param_error == ()
