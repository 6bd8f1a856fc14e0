"""A repeated entry of a list option is refused: ``tune --cases 1,1`` tuned case 1 twice."""
import argparse

import pytest

from eha_design.cli import main
from eha_design.cli.common import case_list, float_list, nonneg_float_list, positive_float_list


@pytest.mark.parametrize("parse, text, message", [
    (case_list, "1,1", "1 is given twice"), (case_list, "3, 1,3", "3 is given twice"),
    (float_list, "10,10", "10 is given twice"), (float_list, "10,1e1", "1e1 repeats 10"),
    (positive_float_list, "1,2,1", "1 is given twice"), (nonneg_float_list, "0,0.0", "0.0 repeats 0")])
def test_a_repeat_is_refused(parse, text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=f"^{message}$"):
        parse(text)


def test_distinct_entries_pass():
    assert case_list("1,3,4") == (1, 3, 4) and float_list("10, 20") == (10.0, 20.0)


@pytest.mark.parametrize("argv, option", [
    (["tune", "--controller", "pid", "--cases", "1,1"], "--cases"),
    (["stiffness", "--frequencies", "10,10"], "--frequencies"),
    (["causal", "--case", "1", "--rho", "1,1"], "--rho"),
    (["export", "--target", "c", "--cases", "3,3"], "--cases")])
def test_cli_exits_2_before_any_work(tmp_path, capsys, argv, option):
    out = tmp_path / "x"
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(out)])
    assert exc.value.code == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(f"argument {option}: {argv[-1].split(',')[0]} is given twice "
                            f"(see eha-design {argv[0]} --help)")
