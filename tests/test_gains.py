"""Gains files: round trip, the shipped defaults and their rule, and every kind of bad file."""

import json

import pytest

from eha_design import GainsError, builtin_plant
from eha_design.controllers import pid, rsmc, starting_gains
from eha_design.controllers.gains import GainSet, GainSpec, default_gains, load_gains, register_gain_spec

PID_GAINS = {"Kp_x": 80.0, "Ki_x": 2000.0, "Kp_w": 2.5, "Ki_w": 300.0, "Kp_i": 4.0, "Ki_i": 2500.0}


def _write(tmp_path, data, name="g.json"):
    f = tmp_path / name
    f.write_text(data if isinstance(data, str) else json.dumps(data))
    return f


def test_round_trip(tmp_path):
    g = GainSet("pid", PID_GAINS, {"source": "test", "cases": [1, 3], "plant": "li2018", "seed": 0,
                                   "cost": 1.5e-5, "status": "converged", "options": {"max_iter": 10}})
    f = g.write(tmp_path / "sub" / "g.json")
    back = load_gains(f)
    assert back == g and back.origin == str(f)
    assert back.vector() == [PID_GAINS[n] for n in pid.GAIN_NAMES]
    text = f.read_text()
    assert text.index('"controller"') < text.index('"source"') < text.index('"gains"')
    # values are written to full precision
    g2 = g.replace(Kp_x=1 / 3)
    assert load_gains(g2.write(tmp_path / "g2.json")).values["Kp_x"] == 1 / 3


def test_shipped_defaults_load_and_are_the_rule():
    """The default files are what the documented rule gives on the built-in plant."""
    plant = builtin_plant()
    for name, module in (("pid", pid), ("rsmc", rsmc)):
        g = default_gains(name)
        assert g.controller == name and "source" in g.metadata
        assert starting_gains(name, plant) == g
        again = module.design_gains(plant)
        for k, v in g.values.items():
            assert again.values[k] == pytest.approx(v, rel=1e-5), (name, k)


def test_paper_table1_format_is_readable_as_json():
    from importlib import resources

    data = json.loads(resources.files("eha_design").joinpath("data", "paper_table1.json").read_text())
    assert data["controller"] == "vdc" and set(data["gains"]) == {"lambda", *(f"k{i}" for i in range(1, 8))}


def test_user_plant_gets_gains_from_the_rule(small_plant_file):
    from eha_design import PlantParams

    small = PlantParams.from_toml(small_plant_file)
    g = starting_gains("pid", small)
    assert g.metadata["plant"] == str(small_plant_file)
    assert g.values != default_gains("pid").values


BAD = [
    ("not json", "{", "not valid JSON"),
    ("list", [1, 2], "one JSON object"),
    ("no controller", {"gains": PID_GAINS}, "missing key 'controller'"),
    ("no gains", {"controller": "pid"}, "missing key 'gains'"),
    ("unknown top key", {"controller": "pid", "gains": PID_GAINS, "comment": "x"}, "unknown key 'comment'"),
    ("unknown controller", {"controller": "lqr", "gains": PID_GAINS}, "'lqr' is not a known controller"),
    ("gains not object", {"controller": "pid", "gains": [1, 2]}, "gains = [1, 2]"),
    ("unknown gain", {"controller": "pid", "gains": {**PID_GAINS, "Kd_x": 1.0}}, "gains.Kd_x is not a gain"),
    ("missing gain", {"controller": "pid", "gains": {k: v for k, v in PID_GAINS.items() if k != "Ki_i"}},
     "gains.Ki_i is missing"),
    ("missing gains", {"controller": "pid", "gains": {"Kp_x": 80.0}},
     "5 gains of controller 'pid' are missing: Ki_x, Kp_w, Ki_w, Kp_i, Ki_i ("),
    ("string value", {"controller": "pid", "gains": {**PID_GAINS, "Kp_x": "80"}}, "gains.Kp_x = '80' is not a number"),
    ("bool value", {"controller": "pid", "gains": {**PID_GAINS, "Kp_x": True}}, "gains.Kp_x = True is not a number"),
    ("nan", '{"controller": "pid", "gains": {"Kp_x": NaN, "Ki_x": 1, "Kp_w": 1, "Ki_w": 1, "Kp_i": 1, '
     '"Ki_i": 1}}', "gains.Kp_x = nan is not a finite number"),
    ("negative", {"controller": "pid", "gains": {**PID_GAINS, "Kp_w": -2.5}}, "gains.Kp_w = -2.5 must be positive"),
    ("zero", {"controller": "rsmc", "gains": {"lambda_s": 300, "zeta_h": 0.02, "omega_h": 3476, "k_s": 1000,
                                             "eta": 0.0, "phi": 1e-7}}, "gains.eta = 0.0 must be positive"),
    ("bad cases", {"controller": "pid", "gains": PID_GAINS, "cases": "1"}, "cases = '1' has the wrong type"),
    ("bad case entry", {"controller": "pid", "gains": PID_GAINS, "cases": [1, "2"]}, "cases = [1, '2']"),
    ("bad seed", {"controller": "pid", "gains": PID_GAINS, "seed": 1.5}, "seed = 1.5 has the wrong type"),
]


@pytest.mark.parametrize("label,data,expect", BAD, ids=[b[0] for b in BAD])
def test_bad_gains_files(tmp_path, label, data, expect):
    f = _write(tmp_path, data)
    with pytest.raises(GainsError) as exc:
        load_gains(f)
    msg = str(exc.value)
    assert msg.startswith(str(f)) and expect in msg and "\n" not in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(GainsError, match="cannot read gains file"):
        load_gains(tmp_path / "nope.json")


def test_gain_spec_rules_and_registration():
    spec = GainSpec("toy_ctrl", ("a", "b", "c"), {"b": "nonneg", "c": "real"})
    register_gain_spec(spec)
    register_gain_spec(spec)  # the same spec again is fine
    g = GainSet("toy_ctrl", {"a": 1.0, "b": 0.0, "c": -3.0})
    assert g.vector(["c", "a"]) == [-3.0, 1.0]
    with pytest.raises(GainsError, match="must be >= 0"):
        GainSet("toy_ctrl", {"a": 1.0, "b": -1e-9, "c": 0.0})
    with pytest.raises(GainsError, match="already registered"):
        register_gain_spec(GainSpec("toy_ctrl", ("a",)))
    with pytest.raises(GainsError, match="not in"):
        GainSpec("x", ("a",), {"a": "positive"})
    with pytest.raises(GainsError, match="gains.a = 0 must be positive"):
        g.replace(a=0)  # a changed copy is validated again


def test_projection_bounds_out_of_order_are_refused_at_load(tmp_path):
    """Definition 1 needs a < b for every estimate: the vdc spec holds every a_<p>/b_<p> pair."""
    from eha_design.vdc.design import derive, load_design

    spec = default_gains("vdc").spec
    params = derive(load_design()).design.parameters
    assert set(spec.below) == {(f"a_{p.name}", f"b_{p.name}") for p in params}
    data = default_gains("vdc").to_dict()
    for a, b in ((100.0, 10.0), (10.0, 10.0)):
        data["gains"].update(a_m_e=a, b_m_e=b)
        f = _write(tmp_path, data)
        with pytest.raises(GainsError) as exc:
            load_gains(f)
        msg = str(exc.value)
        assert str(f) in msg and f"gains.a_m_e = {a!r}" in msg and f"gains.b_m_e = {b!r}" in msg


def test_bad_options_derivatives_names_the_file(tmp_path):
    data = default_gains("vdc").to_dict()
    data["options"] = {"derivatives": "bogus"}
    f = _write(tmp_path, data)
    with pytest.raises(GainsError, match=f"{f}: options.derivatives = 'bogus' must be one of filter, exact"):
        load_gains(f)


@pytest.mark.parametrize("share", [5, -0.5, "half", True, None])
def test_a_bad_flat_rates_option_names_the_file(tmp_path, share):
    """A file's ``options.flat_rates`` builds its loop (``build_options``): a value outside
    [0, 1] or not a number is refused with the file, the key and the value."""
    from eha_design.controllers.gains import build_options

    data = default_gains("vdc").to_dict()
    data["options"] = {"derivatives": "filter", "flat_rates": share}
    f = _write(tmp_path, data)
    with pytest.raises(GainsError, match=f"{f}: options.flat_rates = {share!r} must be a number in"):
        build_options(load_gains(f))
