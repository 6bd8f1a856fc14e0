"""A design parameter's bad number named its place twice ("...parameter 1: ...parameter 1: k = ...")."""
from importlib import resources

import pytest

from eha_design.cli import main
from eha_design.errors import DesignError
from eha_design.vdc.design import load_design

SOURCE = resources.files("eha_design").joinpath("data", "design_eha5.toml").read_text()
PLACE = "subsystem 1 (actuator): parameter 1:"


@pytest.mark.parametrize("old, new, tail", [("k = 3e+00,", 'k = "3",', "k = '3' is not a number"),
                                            ("c = 9e-02 }", 'c = "x" }', "c = 'x' is not a number")])
def test_the_place_is_named_once(tmp_path, capsys, old, new, tail):
    assert SOURCE.count(old) == 1
    f = tmp_path / "D.toml"
    f.write_text(SOURCE.replace(old, new))
    with pytest.raises(DesignError) as exc:
        load_design(str(f))
    assert str(exc.value) == f"{f}: {PLACE} {tail}"
    assert main(["verify", "--design", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].count("parameter 1:") == 1 and err[0].count("D.toml") == 1


def test_a_parameter_range_error_still_names_its_place(tmp_path):
    f = tmp_path / "D.toml"
    f.write_text(SOURCE.replace("k = 3e+00,", "k = -3.0,"))
    with pytest.raises(DesignError, match=rf"^{f}: subsystem 1 \(actuator\): parameter 1: parameter m_e: "
                                          r"update gain k = -3\.0 must be positive$"):
        load_design(str(f))
