"""The controller variants as values: what each does around the MPC and between two sampling instants.

Every variant keeps the MPC (eqs 19-49) and the solver; it chooses its v(k-1) (``v_prev``), its extra cost
(``cost``), whether its QPs take the structured path (``structured``) and the forces and moments it applies
while the plant integrates (``tau0``, ``advance``, and ``wrench`` at a control sample when thrusters or
sensors are in the loop). A value carries its own gains and is static under ``jit`` (frozen, hashable);
``closedloop.SimConfig.controller`` holds one, and ``closedloop.step`` passes each call one ``Context``.

- ``Paper``: Algorithm 1 as published, eq. (52) with the measured v as v(k-1); ``hold``: tau evaluated
  once at the sampling instant and held over the period (``SimConfig.inversion = "hold"``).
- ``InnerLoop``: an inner velocity loop of gain K = ``inner_gain`` (1/s) around eq. (52) at every RK4 stage,
  tau(t) = M_nom (u/T + K (v_ref(t) - v(t))) + N_nom(s(t), v(t)), v_ref ramping from the previous command
  to the new one over the period (``inversion.tau_inner``); the MPC's v(k-1) is the previous command.
- ``Attitude``: ``InnerLoop`` plus ``mpc.AttitudeCost`` (``q_att`` on roll, pitch and yaw - initial heading,
  ``q_rate`` on the angular rates, over the horizon); its H depends on the attitude, so its QPs take the
  generic path.
- ``Observed`` (``dob``): ``InnerLoop`` minus a disturbance observer's estimate of the lumped model residual
  (``observer``, bandwidth L = ``obs_gain`` 1/s per axis, its state integrated with the plant's by RK4):
  tau = ``inversion.tau_dob``. On the kinematic plant it is ``InnerLoop`` (no forces).
- ``ObservedAttitude`` (``dob_attitude``): ``Observed`` plus ``Attitude``'s cost terms (generic QP path).

None of the variants but ``Paper`` is in the paper (docs/robustness.md). A new variant is a new value.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from auvjax import inversion, mpc, observer, plants
from auvjax.params import MPCConfig, VehicleParams


class Context(NamedTuple):
    """One sampling instant's values a controller reads (``closedloop.step`` builds it)."""

    plant_p: VehicleParams  # the simulated plant (``advance`` integrates it)
    nominal_p: VehicleParams  # the controller's model (inversion, observer)
    s: jax.Array  # the pose the controller sees at the instant
    v: jax.Array  # the body velocity it sees
    v_prev: jax.Array  # the MPC's v(k-1)
    u: jax.Array  # the increment u(k) (eq. 50)
    dhat: jax.Array  # the observer's residual estimate at the instant (zeros without one)
    d: jax.Array  # the disturbance velocity of the period (eq. 61-63)
    T: float  # the sampling period (s)
    substeps: int  # RK4 sub-steps per period
    tau0: jax.Array | None = None  # the instant's wrench (``tau0``), set once computed


@dataclasses.dataclass(frozen=True)
class Paper:
    """Algorithm 1 as published: eq. (52) with the measured v as v(k-1); ``hold``: tau held over T."""

    name: ClassVar[str] = "paper"
    structured: ClassVar[bool] = True
    hold: bool = False

    def validate(self, T: float, substeps: int) -> None:
        pass

    def cost(self, m: MPCConfig) -> mpc.AttitudeCost | None:
        return None

    def v_prev(self, v, v_cmd):
        return v

    def tau0(self, c: Context):
        return inversion.tau(c.nominal_p, c.s, c.v, c.u / c.T)  # eq. (52)

    def advance(self, c: Context):
        """The period on the dynamic plant with ideal actuators: the next (s, v, dhat)."""
        vdot = c.u / c.T  # eq. (51)
        if self.hold:  # tau0, the sampling instant's eq. (52), held over the period
            s1, v1 = plants.dynamic_step(c.plant_p, c.s, c.v, lambda s_, v_: c.tau0, c.d, c.T, c.substeps)
        else:
            s1, v1 = plants.dynamic_step(c.plant_p, c.s, c.v, lambda s_, v_: inversion.tau(c.nominal_p, s_, v_, vdot),
                                         c.d, c.T, c.substeps)
        return s1, v1, c.dhat

    def wrench(self, c: Context, t, s, v, z):
        """The law at a control sample t (thrusters or sensors on): eq. (52) at the sampled state."""
        return c.tau0 if self.hold else inversion.tau(c.nominal_p, s, v, c.u / c.T)

    def z0(self, c: Context):
        return c.dhat  # no observer: the carry's zeros pass through

    def observe(self, c: Context, s, v, z, tau_m, h):
        return z

    def dhat_of(self, c: Context, v, z):
        return z


def _gain_check(name: str, gain: float, T: float, substeps: int) -> None:
    # RK4's real-axis stability limit is 2.78; the loop's pole is -gain per sub-step h
    if not (0.0 < gain <= 2.0 * substeps / T):
        raise ValueError(f"{name} must be in (0, 2 substeps / T] = (0, {2.0 * substeps / T:g}] 1/s, got {gain!r}")


@dataclasses.dataclass(frozen=True)
class InnerLoop:
    """An inner velocity loop of gain K = ``inner_gain`` (1/s) around eq. (52) at every RK4 stage, v_ref
    ramping from v(k-1) to v(k) over the period; v(k-1) is the previous command."""

    name: ClassVar[str] = "innerloop"
    structured: ClassVar[bool] = True
    inner_gain: float = 10.0

    def validate(self, T: float, substeps: int) -> None:
        _gain_check("inner_gain", self.inner_gain, T, substeps)

    def cost(self, m: MPCConfig) -> mpc.AttitudeCost | None:
        return None

    def v_prev(self, v, v_cmd):
        return v_cmd

    def tau_at(self, c: Context):
        def fn(t, s_, v_):
            return inversion.tau_inner(c.nominal_p, s_, v_, c.u / c.T, c.v_prev + c.u * (t / c.T), self.inner_gain)

        return fn

    def tau0(self, c: Context):
        return self.tau_at(c)(jnp.zeros((), c.s.dtype), c.s, c.v)

    def advance(self, c: Context):
        s1, v1 = plants.dynamic_step(c.plant_p, c.s, c.v, self.tau_at(c), c.d, c.T, c.substeps, timed=True)
        return s1, v1, c.dhat

    def wrench(self, c: Context, t, s, v, z):
        """The law at a control sample t, v_ref at the sample time."""
        return self.tau_at(c)(t, s, v)

    z0, observe, dhat_of = Paper.z0, Paper.observe, Paper.dhat_of


@dataclasses.dataclass(frozen=True)
class _AttitudeTerms:
    """The cost terms ``mpc.AttitudeCost`` added to a law (first base of ``Attitude`` and ``ObservedAttitude``):
    ``q_att`` (1/rad^2) on predicted roll, pitch and yaw - yaw(0), ``q_rate`` (s^2/rad^2) on predicted angular
    rates."""

    structured: ClassVar[bool] = False  # H depends on the attitude: the generic QP path
    q_att: float = 1.0
    q_rate: float = 1.0

    def validate(self, T: float, substeps: int) -> None:
        super().validate(T, substeps)
        if not (self.q_att >= 0.0 and self.q_rate >= 0.0):
            raise ValueError(f"q_att and q_rate must be >= 0, got {self.q_att!r}, {self.q_rate!r}")

    def cost(self, m: MPCConfig) -> mpc.AttitudeCost | None:
        """The extra cost terms; yaw reference: the initial heading."""
        return mpc.AttitudeCost(q_att=self.q_att, q_rate=self.q_rate, yaw_ref=m.s0[5])


@dataclasses.dataclass(frozen=True)
class Attitude(_AttitudeTerms, InnerLoop):
    """``InnerLoop`` plus the attitude cost terms (``_AttitudeTerms``)."""

    name: ClassVar[str] = "attitude"


@dataclasses.dataclass(frozen=True)
class Observed(InnerLoop):
    """The inner loop minus a disturbance observer's estimate of the model residual (``observer``, gain
    L = ``obs_gain`` per axis): its state z is integrated with the plant's; the carry holds delta_hat."""

    name: ClassVar[str] = "dob"
    obs_gain: float = 2.0

    def validate(self, T: float, substeps: int) -> None:
        super().validate(T, substeps)
        _gain_check("obs_gain", self.obs_gain, T, substeps)

    def tau_at(self, c: Context):
        def fn(t, s_, v_, z_):
            return inversion.tau_dob(c.nominal_p, s_, v_, c.u / c.T, c.v_prev + c.u * (t / c.T), self.inner_gain,
                                     observer.estimate(c.nominal_p, self.obs_gain, v_, z_))

        return fn

    def tau0(self, c: Context):
        return self.tau_at(c)(jnp.zeros((), c.s.dtype), c.s, c.v, self.z0(c))

    def advance(self, c: Context):
        L = self.obs_gain
        s1, v1, z1 = plants.dynamic_step_observed(
            c.plant_p, c.s, c.v, self.z0(c), self.tau_at(c),
            lambda s_, v_, z_, tau_: observer.rate(c.nominal_p, L, s_, v_, z_, tau_), c.d, c.T, substeps=c.substeps)
        return s1, v1, observer.estimate(c.nominal_p, L, v1, z1)

    def wrench(self, c: Context, t, s, v, z):
        return self.tau_at(c)(t, s, v, z)

    def z0(self, c: Context):
        return observer.z_of(c.nominal_p, self.obs_gain, c.v, c.dhat)

    def observe(self, c: Context, s, v, z, tau_m, h):
        return observer.sampled(c.nominal_p, self.obs_gain, s, v, z, tau_m, h)

    def dhat_of(self, c: Context, v, z):
        return observer.estimate(c.nominal_p, self.obs_gain, v, z)


@dataclasses.dataclass(frozen=True)
class ObservedAttitude(_AttitudeTerms, Observed):
    """``Observed`` plus the attitude cost terms (``_AttitudeTerms``, as ``Attitude`` has them): the observer
    cancels the model residual, the attitude terms bring roll and pitch back to level when saturated thrusters
    have let them go (the real-hardware margin study, docs/robustness.md)."""

    name: ClassVar[str] = "dob_attitude"


VARIANTS = (Paper, InnerLoop, Attitude, Observed, ObservedAttitude)
Controller = Paper | InnerLoop | Attitude | Observed | ObservedAttitude
NAMES = tuple(k.name for k in VARIANTS)  # ("paper", "innerloop", "attitude", "dob", "dob_attitude"): --controller


def named(name: str, *, hold: bool = False, inner_gain: float = 10.0, q_att: float = 1.0, q_rate: float = 1.0,
          obs_gain: float = 2.0):
    """The controller value a name gives, with these gains (each variant takes the ones it has)."""
    if name == "paper":
        return Paper(hold=hold)
    if name == "innerloop":
        return InnerLoop(inner_gain=inner_gain)
    if name == "attitude":
        return Attitude(inner_gain=inner_gain, q_att=q_att, q_rate=q_rate)
    if name == "dob":
        return Observed(inner_gain=inner_gain, obs_gain=obs_gain)
    if name == "dob_attitude":
        return ObservedAttitude(inner_gain=inner_gain, obs_gain=obs_gain, q_att=q_att, q_rate=q_rate)
    raise ValueError(f"controller must be one of {NAMES}, got {name!r}")
