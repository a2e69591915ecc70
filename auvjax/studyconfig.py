"""A study's closed loop from plain values: the vehicle file's coefficients and [mpc] settings, the path,
the thrusters and the sensors, as the experiment scripts name them.

``sim_config(vehicle=..., actuators=..., sensors=..., ...)`` returns the ``closedloop.SimConfig`` and the
vehicle's ``VehicleParams``. ``cli.study_config`` parses and validates a script's options and calls it; a
library user calls it with the same values (each keyword is the option of the same name, ``--qp-iters`` is
``qp_iters``). Bad values raise the reader's error (``params.VehicleFileError``,
``sensors.SensorFileError``) or ``ValueError``. Imports JAX only when called.
"""

from __future__ import annotations

import functools
import os

from auvjax import params


class NoThrusters(ValueError):
    """A vehicle file without a [thrusters] table, asked for thrusters."""


def thruster_layout(vehicle: str):
    """The ``thrusters.ThrusterLayout`` of a vehicle file (or shipped name)'s [thrusters] table."""
    from auvjax import thrusters

    layout = thrusters.read_thrusters(vehicle)
    if layout is None:
        raise NoThrusters(f"{os.path.basename(vehicle)} has no [thrusters] table (docs/thrusters.md)")
    return layout


def scale_of(vehicle: str = "falcon", trajectory: str = "raster", spec: str = "1") -> float:
    """The trajectory's speed factor: the number ``spec``, or with ``spec="feasible"`` the vehicle's
    feasible one (``thrusters.feasible_time_scale``)."""
    if spec != "feasible":
        return float(spec)
    return _feasible(vehicle, trajectory)


@functools.cache
def _feasible(vehicle: str, trajectory: str) -> float:
    from auvjax import thrusters, trajectories

    return thrusters.feasible_time_scale(params.load_vehicle(vehicle), thrusters.read_thrusters(vehicle),
                                         trajectories.get(trajectory))


def sensor_config(spec: str = "perfect"):
    """The ``sensors.SensorConfig`` of a sensor name or PATH.toml; None for perfect sensing."""
    from auvjax import sensors

    cfg = sensors.load_sensors(spec)
    return None if cfg.perfect else cfg


WATER_MODELS = ("default", "matched", "redraw")


def filter_noise(*, angular: float = 1.0, bias: str = "no", water: str = "default", disturbance: str = "random",
                 T: float = 0.5):
    """The filter's ``estimator.ProcessNoise`` of the study options: the angular noise factor, the acceleration
    bias ("yes"/"no") and the water model (``WATER_MODELS``: ``estimator.ProcessNoise``'s slow current, or
    ``matched_water_noise`` / ``redraw_water_noise`` of the disturbance spec, sampling period T)."""
    from auvjax import disturbances, estimator

    q = estimator.ProcessNoise()
    if angular != 1.0:  # 1: the default tuning, unchanged
        q = estimator.angular_noise(q, angular)
    if bias == "yes":
        q = estimator.with_accel_bias(q)
    if water == "matched":
        q = estimator.matched_water_noise(q, disturbances.parse(disturbance), T)
    elif water == "redraw":
        q = estimator.redraw_water_noise(q, disturbances.parse(disturbance))
    elif water != "default":
        raise ValueError(f"filter water model {water!r}: one of {', '.join(WATER_MODELS)}")
    return q


def actuators_of(vehicle: str = "falcon", *, allocation: str = "qp", thruster_fault: str = "none",
              fault_mode: str = "zero", fault_aware: str = "no", allocation_weights: str = "1,1,1,1,1,1",
              thrust_margin: float = 0.8):
    """The ``actuators.Actuators`` of the vehicle's [thrusters] table and the fault options."""
    from auvjax import actuators as act
    from auvjax import thrusters

    kind, idx, t = thrusters.parse_fault(thruster_fault)
    fault = thrusters.FaultSpec(kind=kind, index=idx, t=t, mode=fault_mode, aware=fault_aware == "yes")
    weights = tuple(float(x) for x in allocation_weights.split(","))
    return act.Actuators(thruster_layout(vehicle), allocation=allocation, fault=fault, weights=weights,
                         margin=float(thrust_margin))


def sim_config(*, vehicle: str = "falcon", trajectory: str | None = None, plant: str | None = None,
               controller=None, dtype: str = "float64", steps: int | None = None, qp_iters: int = 100,
               actuators: str = "ideal", allocation: str = "qp", allocation_weights: str = "1,1,1,1,1,1",
               thrust_margin: float = 0.8, thruster_fault: str = "none",
               fault_mode: str = "zero", fault_aware: str = "no", time_scale: str = "1",
               sensors: str = "perfect", filter_angular_noise: float = 1.0, filter_bias: str = "no",
               filter_water: str = "default", disturbance: str = "random", **overrides):
    """(``closedloop.SimConfig``, ``VehicleParams``) of a study's options.

    Args:
        vehicle: vehicle file PATH.toml or shipped name (coefficients, [mpc], [thrusters]).
        trajectory: built-in path name or waypoint file (None: ``SimConfig``'s raster).
        plant, controller: as ``SimConfig`` (None: its default); controller a name or a value.
        dtype, steps, qp_iters: float64 or float32; steps per run (None: the whole path); ADMM
            iterations per warm-started QP.
        actuators: "ideal" (the paper's) or "thrusters" (the vehicle's table, with ``allocation``,
            ``thruster_fault``, ``fault_mode``, ``fault_aware``; the MPC's limits at the thrusters' top speed).
        time_scale: speed factor on the path, or "feasible"; "1" with ideal actuators leaves the path
            unwrapped (the paper's rows unchanged).
        sensors, filter_angular_noise, filter_bias, filter_water: sensor name or PATH.toml; the filter's
            process noise (``filter_noise``), its water model of ``disturbance`` (the spec the runs use).
        overrides: further ``SimConfig`` fields, applied last.
    """
    from auvjax import actuators as act
    from auvjax import closedloop, trajectories

    p, mpc = params.read_vehicle(vehicle)
    kw = dict(mpc=mpc, dtype=dtype, n_steps=steps, qp=closedloop.MPC_QP._replace(iters=qp_iters))
    if plant is not None:
        kw["plant"] = plant
    if controller is not None:
        kw["controller"] = controller
    if trajectory is not None:
        kw["trajectory"] = trajectories.get(trajectory)
    thrust = actuators == "thrusters"
    if thrust or time_scale != "1":
        kw["trajectory"] = trajectories.time_scaled(kw.get("trajectory", trajectories.RASTER),
                                                    scale_of(vehicle, trajectory or "raster", time_scale))
    if thrust:
        kw["actuators"] = actuators_of(vehicle, allocation=allocation, thruster_fault=thruster_fault,
                                       fault_mode=fault_mode, fault_aware=fault_aware,
                                       allocation_weights=allocation_weights, thrust_margin=thrust_margin)
        kw["mpc"] = act.top_speed_mpc(kw["actuators"], p, kw["mpc"])
    if sensors != "perfect":
        kw["sensing"] = sensor_config(sensors)
        from auvjax import estimator

        q = filter_noise(angular=filter_angular_noise, bias=filter_bias, water=filter_water,
                         disturbance=disturbance, T=kw["mpc"].T)
        if q != estimator.ProcessNoise():
            kw["est_noise"] = q
    kw.update(overrides)
    return closedloop.SimConfig(**kw), p
