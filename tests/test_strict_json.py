"""modes --json and modes.json are strict JSON: a loop that diverged while settling has no
ripple size, and it was written ``"ripple_V": Infinity``."""
import json
import math
from importlib import resources

from eha_design.analysis.modes import ModeAnalysis
from eha_design.io import strict_json_data
from eha_design.cli import main


def _strict(text):
    def refuse(c):
        raise ValueError(f"not strict JSON: {c}")
    return json.loads(text, parse_constant=refuse)


def test_strict_json_data_nulls_every_non_finite_number():
    data = {"a": [1.0, math.inf, (-math.inf, "x")], "b": {"c": math.nan, "d": 2}, "e": None}
    assert strict_json_data(data) == {"a": [1.0, None, [None, "x"]], "b": {"c": None, "d": 2}, "e": None}


def test_a_diverged_analysis_has_null_ripples():
    a = ModeAnalysis("vdc", "li2018", "typical", 0.05, "t = 0 s", (), (), 0, settled=False,
                     limited_share=1.0, ripple_V=math.inf, ripple_A=math.inf)
    d = _strict(json.dumps(a.to_dict(), allow_nan=False))
    assert d["ripple_V"] is None and d["ripple_A"] is None and d["settled"] is False


def test_cli_writes_strict_json_for_a_loop_that_diverges(tmp_path, capsys):
    shipped = json.loads(resources.files("eha_design").joinpath("data", "vdc_tuned.json").read_text())
    shipped["gains"]["k1"] = 1e300
    gains = tmp_path / "huge.json"
    gains.write_text(json.dumps(shipped))
    out = tmp_path / "z"
    assert main(["modes", "--controller", "vdc", "--gains", str(gains), "--json", "--out", str(out)]) == 1
    printed = _strict(capsys.readouterr().out)
    written = _strict((out / "modes.json").read_text())
    assert printed == written
    vdc = written["controllers"]["vdc"]
    assert not vdc["stable"] and vdc["ripple_V"] is None and vdc["ripple_A"] is None
