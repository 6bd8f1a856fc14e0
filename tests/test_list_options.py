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


@pytest.mark.parametrize("text, message", [("1,,2", "'1,,2' has an empty item"), ("1,2,", "'1,2,' has an empty item"),
                                           (",".join(str(k) for k in range(1, 102)), "101 values, more than 100")])
def test_an_empty_item_and_a_list_too_long_are_refused(text, message):
    """"--rho 1,,2" ran rho 1 and 2, and 5000 frequencies were accepted and started."""
    with pytest.raises(argparse.ArgumentTypeError, match=message):
        float_list(text)
    assert len(float_list(",".join(str(k) for k in range(1, 101)))) == 100  # the limit itself passes


@pytest.mark.parametrize("argv, words", [
    (["stiffness", "--controller", "vdc,,pid"], "--controller 'vdc,,pid' has an empty item"),
    (["bench", "verify", "verify"], "benchmark 'verify' is named twice"),
    (["bench", "--repeat", "1000000"], "--repeat = 1000000 must be in [1, 100]")])
def test_list_like_options_refuse_empty_items_repeats_and_huge_counts(capsys, argv, words):
    assert main(argv) == 2 and words in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["causal", "--case", "1"], ["simulate"], ["tune", "--controller", "pid", "--out", "g.json"]])
def test_an_unrecognised_argument_points_to_the_commands_own_help(capsys, argv):
    command = argv[0]
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--bogus"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "unrecognized arguments: --bogus" in err and f"(see eha-design {command} --help)" in err
