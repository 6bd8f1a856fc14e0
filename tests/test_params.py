"""Parameter sets: the built-in li2018 and validation of user plant files."""

import math
import subprocess
import sys

import pytest

from eha_design import ParameterError, PlantParams, builtin_plant
from eha_design.plant.params import PARAMETER_NAMES


def test_li2018_values():
    p = builtin_plant()
    assert p.source == "li2018"
    assert math.isclose(p.V_p, 7.25e-6 / (2 * math.pi), rel_tol=1e-12)
    assert p.C_el == 1.569e-12 and p.m_e == 30.0 and p.u_max == 270.0
    assert p.b_n < 0 < p.b_p


def test_toml_round_trip(tmp_path):
    p = builtin_plant()
    f = tmp_path / "p.toml"
    f.write_text(p.to_toml())
    assert PlantParams.from_toml(f) == p


def _write(tmp_path, changes=None, drop=None, extra=None, raw=None):
    p = builtin_plant().as_dict()
    p.update(changes or {})
    if drop:
        del p[drop]
    lines = [f"{k} = {v!r}" if not isinstance(v, str) else f"{k} = {v}" for k, v in p.items()]
    if extra:
        lines.append(extra)
    f = tmp_path / "plant.toml"
    f.write_text(raw if raw is not None else "\n".join(lines) + "\n")
    return f


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        (dict(changes={"m_e": -30.0}), "m_e = -30.0 must be positive"),
        (dict(changes={"L_e": 0.0}), "L_e = 0.0 must be positive"),
        (dict(changes={"C_el": -1e-12}), "C_el = -1e-12 must be >= 0"),
        (dict(changes={"J_m": "nan"}), "J_m = nan is not a finite number"),
        (dict(changes={"E_e": "inf"}), "E_e = inf is not a finite number"),
        (dict(changes={"R_e": '"high"'}), "R_e = 'high' is not a number"),
        (dict(changes={"b_n": 0.7}), "b_n < b_p"),
        (dict(changes={"b_p": 300.0}), "the dead zone must lie within the bus voltage"),  # (piston-mode divided by 0)
        (dict(changes={"b_n": -300.0}), "got b_n = -300.0, b_p = 0.5, u_max = 270.0"),
        (dict(drop="K_vis"), "missing parameter key 'K_vis'"),
        (dict(extra="K_x = 1.0"), "unknown parameter key 'K_x'"),
        (dict(raw="m_e = = 3\n"), "not valid TOML"),
    ],
)
def test_bad_plant_files(tmp_path, kwargs, needle):
    f = _write(tmp_path, **kwargs)
    with pytest.raises(ParameterError) as exc:
        PlantParams.from_toml(f)
    msg = str(exc.value)
    assert needle in msg and str(f) in msg and "\n" not in msg


def test_cli_negative_mass_exits_2_naming_m_e(tmp_path):
    f = _write(tmp_path, changes={"m_e": -30.0})
    out = tmp_path / "out.csv"
    r = subprocess.run([sys.executable, "-m", "eha_design", "simulate", "--plant", str(f),
                        "--csv", str(out)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "m_e" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_every_parameter_has_a_rule():
    p = builtin_plant()
    assert set(p.as_dict()) == set(PARAMETER_NAMES)
    with pytest.raises(ParameterError, match="unknown parameter key 'mass'"):
        p.replace(mass=3.0)
