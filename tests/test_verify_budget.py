"""verify's time budget: a budget the alarm timer cannot hold was a traceback (1e10, inf, nan)
or an itimer_error (-1), from the CLI and from eha_design.verify."""
import math
import signal

import pytest

import eha_design
from eha_design.cli import main
from eha_design.errors import EHAInputError
from eha_design.limits import MAX_VERIFY_BUDGET_S
from eha_design.vdc import deciding
from eha_design.vdc.design import load_design


@pytest.mark.parametrize("budget", ["1e10", str(MAX_VERIFY_BUDGET_S * 2), "inf", "nan", "-1", "0"])
def test_cli_refuses_the_budget(capsys, budget):
    with pytest.raises(SystemExit) as exc:
        main(["verify", "--budget", budget])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--budget" in err[-1] and budget in err[-1] and "Traceback" not in "\n".join(err)


def test_cli_help_states_the_maximum(capsys):
    with pytest.raises(SystemExit):
        main(["verify", "--help"])
    assert f"at most {MAX_VERIFY_BUDGET_S:g} s" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("budget", [math.inf, math.nan, -1.0, 0.0, 1e10, MAX_VERIFY_BUDGET_S * 1.01, True, "3"])
def test_python_verify_refuses_the_budget_before_any_work(budget):
    before = signal.getsignal(signal.SIGALRM)
    with pytest.raises(ValueError, match="budget") as exc:
        eha_design.verify(load_design(), budget=budget)
    assert isinstance(exc.value, EHAInputError)
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) is before


def test_none_is_still_no_limit_and_the_maximum_is_accepted():
    with deciding.time_budget(None, "step"):
        assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert deciding.check_budget(None) is None
    with deciding.time_budget(MAX_VERIFY_BUDGET_S, "step"):
        assert signal.getitimer(signal.ITIMER_REAL)[0] > MAX_VERIFY_BUDGET_S - 60
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    with pytest.raises(ValueError, match="budget"):
        with deciding.time_budget(math.inf, "step"):
            pass
