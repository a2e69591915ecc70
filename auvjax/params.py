"""Falcon vehicle parameters (Table 1) and the paper's MPC settings (Section 4).

``VehicleParams`` is an immutable pytree: every hydrodynamic coefficient is its own
leaf, so a batch of perturbed vehicles is the same NamedTuple with a leading axis and
``jax.grad`` returns one named derivative per coefficient.

Frames (chosen once, used everywhere): the inertial frame is ENU (z up, as Section 2.1
says and as s(0) = [0, 6, -52] and the trajectories (64)-(65) need), the body frame is
x fore, y larboard (port), z up. Table 1's centre of buoyancy comes from Falcon's
identification (Proctor 2014) in Fossen's FRD body frame (z down; z_B < 0 puts the
centre of buoyancy *above* the centre of gravity) and eq. (13) is Fossen's NED formula.
We keep Table 1's numbers here and convert them once, in ``model.g``, to the FLU body
frame (x, -y, -z); see ``model.g`` for the derivation.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import NamedTuple

from auvjax import io


class VehicleParams(NamedTuple):
    """Table 1 (Falcon). SI units; added-mass terms are negative as in the paper."""

    m: float = 116.0  # kg
    b: float = 116.2  # kg, buoyancy expressed as a mass (B = b g)
    g: float = 9.8  # N/kg
    Ix: float = 9.3  # kg m^2
    Iy: float = 14.9
    Iz: float = 13.1
    xB: float = -0.00045  # m, centre of buoyancy, Falcon FRD body frame
    yB: float = -0.00128
    zB: float = -0.04298
    # added mass, eq. (9): M_A = -diag(X_dvx, ...)
    X_dvx: float = -167.6  # kg
    Y_dvy: float = -477.2
    Z_dvz: float = -235.7
    K_dwx: float = -11.6  # kg m^2
    M_dwy: float = -15.5
    N_dwz: float = -15.9
    # linear damping, D(v)
    X_vx: float = 26.9  # kg/s
    Y_vy: float = 35.8
    Z_vz: float = 6.19
    K_wx: float = 3.0  # kg m^2/(s rad)
    M_wy: float = 4.9
    N_wz: float = 3.5
    # quadratic damping, D(v)
    X_vxvx: float = 241.3  # kg/m
    Y_vyvy: float = 503.8
    Z_vzvz: float = 119.1
    K_wxwx: float = 101.6  # kg m^2/rad^2
    M_wywy: float = 59.9
    N_wzwz: float = 76.9


FALCON = VehicleParams()

VEHICLES_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "vehicles")
# the tables of a vehicle file and the coefficients each holds (Table 1's order)
VEHICLE_TABLES = {
    "rigid_body": ("m", "b", "g", "Ix", "Iy", "Iz", "xB", "yB", "zB"),
    "added_mass": ("X_dvx", "Y_dvy", "Z_dvz", "K_dwx", "M_dwy", "N_dwz"),
    "linear_damping": ("X_vx", "Y_vy", "Z_vz", "K_wx", "M_wy", "N_wz"),
    "quadratic_damping": ("X_vxvx", "Y_vyvy", "Z_vzvz", "K_wxwx", "M_wywy", "N_wzwz"),
}
VEHICLE_META = ("name", "source")
VEHICLE_OPTIONAL = ("mpc", "thrusters", "sensors")  # [thrusters], [sensors]: read by thrusters / sensors
# the optional [mpc] table: the Section 4 settings that belong to a vehicle (its limits and weights)
VEHICLE_MPC = ("qy", "qu", "u_max", "X_min", "X_max")


class VehicleFileError(ValueError):
    """A vehicle file that cannot be used; the message names the file, the key and the problem."""


def load_vehicle(path: str) -> VehicleParams:
    """A vehicle's coefficients from a TOML file laid out like ``vehicles/falcon.toml``.

    Args:
        path: the file; a bare name such as "falcon" means ``auvjax/vehicles/<name>.toml``.

    Returns:
        The ``VehicleParams`` (every coefficient as the float the file spells).

    Raises:
        VehicleFileError: see ``read_vehicle``.
    """
    return read_vehicle(path)[0]


def read_vehicle(path: str, mpc: MPCConfig | None = None) -> tuple[VehicleParams, MPCConfig]:
    """A vehicle file's coefficients and its MPC settings.

    Args:
        path: as ``load_vehicle``.
        mpc: the settings the file's optional [mpc] table (qy, qu, u_max, X_min, X_max) replaces
            entries of; ``PAPER_MPC`` when None.

    Returns:
        (``VehicleParams``, ``MPCConfig``): the settings are ``mpc`` itself when the file has no [mpc].

    Raises:
        VehicleFileError: unreadable or malformed TOML, a missing or unknown key, a value that is not a
            finite number, a non-positive mass, buoyancy, gravity or inertia, or a mass matrix
            M = M_RB + M_A that is not positive definite (a diagonal entry m - X_dvx, ..., Iz - N_dwz <= 0).
    """
    if os.sep not in path and not path.endswith(".toml"):
        path = os.path.join(VEHICLES_DIR, f"{path}.toml")
    where = os.path.basename(path)
    doc = io.read_toml(path, VehicleFileError)
    unknown = [k for k in doc if k not in VEHICLE_TABLES and k not in VEHICLE_META and k not in VEHICLE_OPTIONAL]
    if unknown:
        raise VehicleFileError(f"{where}: unknown key {unknown[0]!r}; tables: {', '.join(VEHICLE_TABLES)}, "
                               f"{', '.join(VEHICLE_OPTIONAL)}")
    values = {}
    for table, names in VEHICLE_TABLES.items():
        t = doc.get(table)
        if not isinstance(t, dict):
            raise VehicleFileError(f"{where}: missing table [{table}]")
        extra = [k for k in t if k not in names]
        if extra:
            raise VehicleFileError(f"{where}: unknown key {table}.{extra[0]}; allowed: {', '.join(names)}")
        for n in names:
            if n not in t:
                raise VehicleFileError(f"{where}: missing key {table}.{n}")
            x = t[n]
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise VehicleFileError(f"{where}: {table}.{n} must be a finite number, got {x!r}")
            values[n] = float(x)
    for n in ("m", "b", "g", "Ix", "Iy", "Iz"):
        if values[n] <= 0.0:
            raise VehicleFileError(f"{where}: rigid_body.{n} must be > 0, got {values[n]!r}")
    for rigid, added in (("m", "X_dvx"), ("m", "Y_dvy"), ("m", "Z_dvz"), ("Ix", "K_dwx"), ("Iy", "M_dwy"),
                         ("Iz", "N_dwz")):
        if not values[rigid] - values[added] > 0.0:
            raise VehicleFileError(f"{where}: M not positive definite: {rigid} - {added} = "
                                   f"{values[rigid] - values[added]!r} <= 0")
    return VehicleParams(**values), _vehicle_mpc(where, doc.get("mpc", {}), PAPER_MPC if mpc is None else mpc)


def _vehicle_mpc(where: str, t, base: MPCConfig) -> MPCConfig:
    if not isinstance(t, dict):
        raise VehicleFileError(f"{where}: mpc must be a table [mpc]")
    extra = [k for k in t if k not in VEHICLE_MPC]
    if extra:
        raise VehicleFileError(f"{where}: unknown key mpc.{extra[0]}; allowed: {', '.join(VEHICLE_MPC)}")
    kw = {}
    for k, x in t.items():
        size = {"qy": None, "qu": None, "u_max": 6}.get(k, 12)
        xs = [x] if size is None else x
        if (not isinstance(xs, list) or (size is not None and len(xs) != size)
                or any(isinstance(e, bool) or not isinstance(e, (int, float)) or math.isnan(e) for e in xs)):
            want = "a number" if size is None else f"a list of {size} numbers"
            raise VehicleFileError(f"{where}: mpc.{k} must be {want}, got {x!r}")
        kw[k] = float(x) if size is None else tuple(float(e) for e in xs)
    for k in ("qy", "qu"):
        if k in kw and not (0.0 < kw[k] < INF):
            raise VehicleFileError(f"{where}: mpc.{k} must be a finite number > 0, got {kw[k]!r}")
    if not kw:
        return base
    try:
        return dataclasses.replace(base, **kw)
    except ValueError as e:
        raise VehicleFileError(f"{where}: mpc: {e}") from None

# Coefficient groups, used by the perturbation specs of later experiments.
ADDED_MASS = ("X_dvx", "Y_dvy", "Z_dvz", "K_dwx", "M_dwy", "N_dwz")
LINEAR_DAMPING = ("X_vx", "Y_vy", "Z_vz", "K_wx", "M_wy", "N_wz")
QUADRATIC_DAMPING = ("X_vxvx", "Y_vyvy", "Z_vzvz", "K_wxwx", "M_wywy", "N_wzwz")
RESTORING = ("m", "b", "xB", "yB", "zB")
# Absolute errors (m) added to the centre of buoyancy xB, yB, zB. With the centre of gravity at the body
# origin, eq. (13) depends on the centres only through r_B - r_G, so these stand for the error of both
# centres together (an r_G error's effect on M_RB and C_RB is left out: the model keeps r_G = 0).
OFFSETS = ("xB_offset", "yB_offset", "zB_offset")
OFFSET_OF = dict(zip(OFFSETS, ("xB", "yB", "zB")))

# --param-error groups (plain Python, so CLIs validate a spec before importing JAX);
# any single coefficient name is accepted as well.
GROUPS = {
    "added_mass": ADDED_MASS,
    "linear_damping": LINEAR_DAMPING,
    "quadratic_damping": QUADRATIC_DAMPING,
    "damping": LINEAR_DAMPING + QUADRATIC_DAMPING,
    "hydrodynamic": ADDED_MASS + LINEAR_DAMPING + QUADRATIC_DAMPING,  # what empirical formulas and CFD leave uncertain
    "mass": ("m",),
    "buoyancy": ("b",),
    "cob": ("xB", "yB", "zB"),
    "restoring": RESTORING,
    "all": ADDED_MASS + LINEAR_DAMPING + QUADRATIC_DAMPING + RESTORING,
    "cob_offset": OFFSETS,  # absolute, in metres: 'cob_offset=0.01' is +-1 cm on each axis
}
PERTURBABLE = GROUPS["all"]  # the coefficients a relative error scales
ERROR_NAMES = PERTURBABLE + OFFSETS  # every name a --param-error spec can hold, in the order it returns them
# The rigid-body quantities at measurement accuracy (held fixed under a hydrodynamic sweep, issue 33):
# m and b weighed to +-2 % of the weight, the centres located to +-1 cm. Assumed, typical of a
# laboratory's trim and inclining tests (docs/robustness.md).
RIGID_BODY = "mass=0.02,buoyancy=0.02,cob_offset=0.01"


def parse_param_error(spec: str) -> tuple[tuple[str, float], ...]:
    """'added_mass=0.2,damping=0.3' -> ((coefficient, relative error), ...); 'none' -> ().

    Args:
        spec: comma-separated NAME=FRACTION items, NAME a coefficient of ``PERTURBABLE``, an offset of
            ``OFFSETS`` (FRACTION is then an absolute error in metres) or a group of ``GROUPS``,
            FRACTION in [0, 1); 'none' or '' for no error. A later item overrides an earlier one for
            the coefficients they share.

    Returns:
        ((name, fraction), ...) in ``ERROR_NAMES`` order (offsets last), each name once.

    Raises:
        ValueError: a malformed item, an unknown name or a fraction outside [0, 1); the message
            starts with "--param-error".
    """
    spec = spec.strip()
    if spec in ("none", ""):
        return ()
    out: dict[str, float] = {}
    for item in spec.split(","):
        name, sep, val = item.partition("=")
        name = name.strip()
        if not sep:
            raise ValueError(f"--param-error items must be NAME=FRACTION, got {item!r}")
        try:
            frac = float(val)
        except ValueError:
            raise ValueError(f"--param-error {name}: fraction must be a number, got {val!r}") from None
        if not (0.0 <= frac < 1.0):
            raise ValueError(f"--param-error {name}: fraction must be in [0, 1), got {frac}")
        if name in GROUPS:
            names = GROUPS[name]
        elif name in ERROR_NAMES:
            names = (name,)
        else:
            raise ValueError(
                f"--param-error: unknown coefficient or group {name!r}; groups: {', '.join(sorted(GROUPS))}; "
                f"coefficients: {', '.join(ERROR_NAMES)}")
        for n in names:
            out[n] = frac
    return tuple((n, out[n]) for n in ERROR_NAMES if n in out)


INF = math.inf


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Section 4 settings. Hashable, so it is a static argument of ``jit``.

    The paper prints Q_y = diag(1, 1, 1, 1, 1, 1, 1) (seven ones) for a 3-D output; we read
    it as Q_y = I_3 (the output is the position, eq. (24)-(25)).
    """

    T: float = 0.5  # s, sampling period
    N: int = 10  # prediction horizon
    qy: float = 1.0  # Q_y = qy I_3
    qu: float = 0.1  # Q_u = qu I_6
    u_max: tuple[float, ...] = (0.2, 0.2, 0.2, 0.05, 0.05, 0.05)  # eq. (30), per step
    # eq. (31): X = [x, y, z, phi_x, phi_y, phi_z, vx, vy, vz, wx, wy, wz]
    X_max: tuple[float, ...] = (
        INF, INF, 0.0, math.pi, 2 * math.pi / 5, math.pi,
        2.0, 2.0, 2.0, math.pi / 18, math.pi / 18, math.pi / 18,
    )
    X_min: tuple[float, ...] = (
        -INF, -INF, -INF, -math.pi, -2 * math.pi / 5, -math.pi,
        -2.0, -2.0, -2.0, -math.pi / 18, -math.pi / 18, -math.pi / 18,
    )
    s0: tuple[float, ...] = (0.0, 6.0, -52.0, 0.0, 0.0, 0.0)
    v0: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def u_min(self) -> tuple[float, ...]:
        return tuple(-x for x in self.u_max)

    def __post_init__(self):
        if self.N < 1:
            raise ValueError(f"MPCConfig.N must be a positive int, got {self.N!r}")
        if not self.T > 0:
            raise ValueError(f"MPCConfig.T must be positive, got {self.T!r}")
        if len(self.u_max) != 6 or any(not x > 0 for x in self.u_max):
            raise ValueError(f"MPCConfig.u_max must be 6 positive numbers, got {self.u_max!r}")
        if len(self.X_max) != 12 or len(self.X_min) != 12:
            raise ValueError("MPCConfig.X_min and X_max must have 12 entries")
        if any(lo > hi for lo, hi in zip(self.X_min, self.X_max)):
            raise ValueError(f"MPCConfig.X_min must not exceed X_max, got {self.X_min} > {self.X_max}")


PAPER_MPC = MPCConfig()
