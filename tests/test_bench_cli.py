"""``eha-design bench``: a benchmarked command that fails is one line and exit 1, the other
benchmarks still run (no traceback)."""

from eha_design import bench
from eha_design.bench.timing import Timing
from eha_design.cli import main


def test_a_failing_benchmark_is_reported_and_the_rest_run(monkeypatch, capsys):
    def broken(repeat):
        raise RuntimeError("bench tune-command: `tune --robust 3` exited 1: the gains validate worse")

    def fine(repeat):
        return Timing("fine step", (0.5,) * repeat)

    monkeypatch.setitem(bench.BENCHMARKS, "broken", broken)
    monkeypatch.setitem(bench.BENCHMARKS, "fine", fine)
    rc = main(["bench", "broken", "fine", "--repeat", "1"])
    out, err = capsys.readouterr()
    assert rc == 1
    assert err.strip().splitlines() == ["eha-design: bench tune-command: `tune --robust 3` exited 1: the gains "
                                        "validate worse"]
    assert "fine step" in out and "Traceback" not in err
