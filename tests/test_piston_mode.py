"""The piston-mode sweep against the closed forms of a mass on an oil spring."""
import dataclasses
import math

import pytest

from eha_design.analysis.piston_mode import piston_mode_sweep
from eha_design.plant.params import builtin_plant


@pytest.fixture(scope="module")
def li2018_sweep():
    return piston_mode_sweep(builtin_plant())


def test_the_stribeck_branch_undamps_the_piston_mode(li2018_sweep):
    p = builtin_plant()
    s = li2018_sweep
    lo, hi = s.band
    # The falling branch lies beyond the tanh smoothing and within a few Stribeck velocities.
    assert p.beta < lo < hi < 5 * p.alpha
    f = s.fastest
    # Mass m_e on the oil spring 4 E_e A_e^2 / V_e, damped by B_e + dF_f/dv:
    omega = math.sqrt(4 * p.E_e * p.A_e ** 2 / (p.V_e * p.m_e))
    assert f.frequency_hz == pytest.approx(omega / (2 * math.pi), rel=0.02)
    assert f.growth_rate == pytest.approx(-(f.friction_slope + p.B_e) / (2 * p.m_e), rel=0.1)
    # Every growing point has a falling friction law that outweighs B_e.
    assert all(q.friction_slope + p.B_e < 0 for q in s.growing)
    assert "grows for piston speeds" in s.summary()


def test_the_damping_cost_follows_from_the_slope_and_the_pressure_authority(li2018_sweep):
    s = li2018_sweep
    c = s.steepest_fall.friction_slope
    w = 2 * math.pi * s.fastest.frequency_hz
    assert s.pressure_per_um == pytest.approx(-c * w * 1e-6 / s.A_e, rel=1e-12)
    assert s.volts_per_um == pytest.approx(s.pressure_per_um / s.pressure_per_volt, rel=1e-12)
    assert s.damped_at_most_m == pytest.approx(1e-6 * builtin_plant().u_max / s.volts_per_um, rel=1e-12)
    # The pump's authority falls with frequency: higher at 10 Hz than at the mode.
    slow = piston_mode_sweep(dataclasses.replace(builtin_plant(), E_e=builtin_plant().E_e * 1e-4))
    assert slow.fastest.frequency_hz < s.fastest.frequency_hz / 50
    assert slow.pressure_per_volt > s.pressure_per_volt


def test_no_stribeck_drop_no_growth():
    p = builtin_plant()
    s = piston_mode_sweep(dataclasses.replace(p, F_s=p.F_c))
    assert s.band is None and not s.growing
    assert "no mode grows" in s.summary()


@pytest.mark.parametrize("bad", [[], [float("nan")], [-0.01], [[0.1]]])
def test_bad_velocities_are_refused(bad):
    with pytest.raises(ValueError, match="velocities"):
        piston_mode_sweep(builtin_plant(), bad)


def test_cli_prints_the_sweep_and_refuses_a_bad_plant(tmp_path, capsys):
    import json

    from eha_design.cli import main

    assert main(["piston-mode"]) == 0
    out = capsys.readouterr().out
    assert "grows for piston speeds" in out and "dF_f/dv" in out
    assert main(["piston-mode", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    s = piston_mode_sweep(builtin_plant())
    assert d["band_m_per_s"] == list(s.band) and d["volts_per_um"] == s.volts_per_um
    bad = tmp_path / "p.toml"
    bad.write_text(builtin_plant().to_toml().replace("m_e = 30.0", "m_e = -30.0"))
    assert main(["piston-mode", "--plant", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "m_e" in err[0] and "p.toml" in err[0]


def test_the_band_is_where_the_growth_changes_sign(li2018_sweep):
    """The band's edges are the growth rate's zero crossings, not the sweep's grid points: the
    command's table (other speeds) showed a growing mode at 30 mm/s beside a band that ended
    at 27.2 mm/s, the grid's last growing point."""
    from eha_design.cli.piston_mode import TABLE_VELOCITIES

    lo, hi = li2018_sweep.band
    table = piston_mode_sweep(builtin_plant(), TABLE_VELOCITIES)
    assert all(lo <= q.v <= hi for q in table.growing) and any(q.v == 0.03 for q in table.growing)
    near = piston_mode_sweep(builtin_plant(), [lo * 0.999, lo * 1.001, hi * 0.999, hi * 1.001])
    assert [q.growth_rate > 0 for q in near.points] == [False, True, True, False]
