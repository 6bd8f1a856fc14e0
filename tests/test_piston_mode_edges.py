"""piston-mode on plants where no mode grows, or where the growing mode does not oscillate:
``damped_at_most_m`` divided by zero (a traceback, also from ``--json``)."""
import dataclasses
import json
import re

import pytest

from eha_design.analysis.piston_mode import piston_mode_sweep
from eha_design.cli import main
from eha_design.errors import ParameterError
from eha_design.plant.params import builtin_plant


def _strict(text):
    def refuse(c):
        raise ValueError(f"not strict JSON: {c}")
    return json.loads(text, parse_constant=refuse)


def _plant_file(tmp_path, key, value):
    text = builtin_plant().to_toml()
    new, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text)
    assert n == 1
    f = tmp_path / "P.toml"
    f.write_text(new)
    return f


@pytest.mark.parametrize("key, value, grows", [("F_s", "1000.0", False), ("F_s", "500.0", False),
                                               ("m_e", "1e300", True), ("m_e", "1e-300", True)])
def test_json_and_text_say_what_grows_without_a_traceback(tmp_path, capsys, key, value, grows):
    f = _plant_file(tmp_path, key, value)
    assert main(["piston-mode", "--plant", str(f), "--json"]) == 0
    d = _strict(capsys.readouterr().out)
    assert d["grows"] is grows and (d["band_m_per_s"] is None) is (not grows)
    assert d["damped_at_most_m"] is None  # nothing to damp against: no bound, not infinity
    assert main(["piston-mode", "--plant", str(f)]) == 0
    out = capsys.readouterr().out
    assert ("no mode grows" in out) is (not grows)
    if grows:  # the m_e extremes: a real mode, for which the cost says nothing
        assert "no damping cost follows" in out


def test_no_falling_branch_has_no_damping_bound():
    p = builtin_plant()
    s = piston_mode_sweep(dataclasses.replace(p, F_s=p.F_c))
    assert s.band is None and s.volts_per_um == 0.0 and s.damped_at_most_m is None
    assert s.to_dict()["grows"] is False


def test_li2018_keeps_its_numbers():
    s = piston_mode_sweep(builtin_plant())
    d = _strict(json.dumps(s.to_dict(), allow_nan=False))
    assert d["grows"] and d["damped_at_most_m"] == pytest.approx(1e-6 * s.u_max / s.volts_per_um)
    assert 0 < d["damped_at_most_m"] < 1e-6


def test_a_plant_that_linearises_to_overflow_is_bad_input(tmp_path, capsys):
    f = _plant_file(tmp_path, "m_e", "1e-320")
    with pytest.raises(ParameterError, match="m_e"):
        piston_mode_sweep(dataclasses.replace(builtin_plant(), m_e=1e-320))
    assert main(["piston-mode", "--plant", str(f), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "P.toml" in err[0] and "m_e = 1e-320" in err[0]
