"""Vehicle files: Falcon's file is Table 1 bit for bit; each class of bad file is refused with one line."""

import os

import pytest

from auvjax import params
from auvjax.params import FALCON

FALCON_TOML = os.path.join(params.VEHICLES_DIR, "falcon.toml")


def test_falcon_file_is_table_1_bit_for_bit():
    v = params.load_vehicle(FALCON_TOML)
    assert v == FALCON and all(type(x) is float for x in v)
    assert params.load_vehicle("falcon") == FALCON  # a bare name: the shipped file
    names = [n for t in params.VEHICLE_TABLES.values() for n in t]
    assert sorted(names) == sorted(params.VehicleParams._fields)


def _write(tmp_path, text):
    p = tmp_path / "v.toml"
    p.write_text(text)
    return str(p)


def _falcon_text():
    return open(FALCON_TOML).read()


BAD = [
    (lambda t: t.replace("Iy = 14.9", ""), "missing key rigid_body.Iy"),
    (lambda t: t.replace("[added_mass]", "[added_mass]\nX_fin = 1.0"), "unknown key added_mass.X_fin"),
    (lambda t: t + "\n[fins]\nx = 1\n", "unknown key 'fins'"),
    (lambda t: t.replace("m = 116.0", "m = nan"), "rigid_body.m must be a finite number, got nan"),
    (lambda t: t.replace("Ix = 9.3", "Ix = -9.3"), "rigid_body.Ix must be > 0, got -9.3"),
    (lambda t: t.replace("X_dvx = -167.6", "X_dvx = 200.0"), "M not positive definite: m - X_dvx = -84.0 <= 0"),
    (lambda t: t.replace("N_wz = 3.5", 'N_wz = "3.5"'), "linear_damping.N_wz must be a finite number, got '3.5'"),
    (lambda t: t.replace("[linear_damping]", "[linear_damping"), "not valid TOML"),
    (lambda t: t.replace("[quadratic_damping]", "[quad_damping]"), "unknown key 'quad_damping'"),
]


@pytest.mark.parametrize("change, message", BAD, ids=[m for _, m in BAD])
def test_bad_vehicle_files_are_refused_naming_key_and_problem(tmp_path, change, message):
    with pytest.raises(params.VehicleFileError) as e:
        params.load_vehicle(_write(tmp_path, change(_falcon_text())))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_missing_file_is_one_line(tmp_path):
    with pytest.raises(params.VehicleFileError, match="no.toml: cannot read"):
        params.load_vehicle(str(tmp_path / "no.toml"))


def test_falcon_file_gives_todays_compiled_program():
    """The engine's static config with Falcon's file equals (and hashes as) the default one: jit reuses one
    program, whose constants are Table 1's floats, so every row is today's bit for bit."""
    from auvjax import montecarlo

    p, mpc = params.read_vehicle("falcon")
    a, b = montecarlo.MCConfig(vehicle=p), montecarlo.MCConfig()
    assert a == b and hash(a) == hash(b) and mpc is params.PAPER_MPC


def test_vehicle_mpc_table_sets_limits_and_weights(tmp_path):
    text = _falcon_text() + "\n[mpc]\nqu = 0.5\nu_max = [1, 1, 1, 0.1, 0.1, 0.1]\n"
    p, mpc = params.read_vehicle(_write(tmp_path, text))
    assert p == FALCON and mpc.qu == 0.5 and mpc.u_max == (1.0, 1.0, 1.0, 0.1, 0.1, 0.1)
    assert mpc.X_max == params.PAPER_MPC.X_max  # keys left out keep the paper's values
    blue, blue_mpc = params.read_vehicle("bluerov2_heavy")
    assert blue.m == 13.5 and blue_mpc.X_max[6:9] == (1.5, 1.5, 1.5)


BAD_MPC = [
    ("[mpc]\nqy = -1\n", "mpc.qy must be a finite number > 0"),
    ("[mpc]\nu_max = [1, 1]\n", "mpc.u_max must be a list of 6 numbers"),
    ("[mpc]\nhorizon = 5\n", "unknown key mpc.horizon"),
    ("[mpc]\nu_max = [1, 1, 1, 1, 1, -1]\n", "mpc: MPCConfig.u_max must be 6 positive numbers"),
    ("[mpc]\nX_max = [-9, -9, -9, -9, -9, -9, -9, -9, -9, -9, -9, -9]\n", "mpc: MPCConfig.X_min must not exceed X_max"),
]


@pytest.mark.parametrize("table, message", BAD_MPC, ids=[m for _, m in BAD_MPC])
def test_bad_vehicle_mpc_tables_are_refused(tmp_path, table, message):
    with pytest.raises(params.VehicleFileError) as e:
        params.read_vehicle(_write(tmp_path, _falcon_text() + "\n" + table))
    assert message in str(e.value) and "\n" not in str(e.value)
