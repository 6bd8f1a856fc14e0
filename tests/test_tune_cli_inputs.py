"""`tune`'s refusals that come before or instead of the work: where its result would go, and
why every start diverged."""

from eha_design.cli import main


def test_a_folder_where_tune_would_put_a_worse_result_is_refused_before_the_work(tmp_path, capsys):
    """Seen: the gains validated worse, went to write NAME.worse.json, found a folder there,
    and the result was lost with a traceback after the whole tune."""
    (tmp_path / "w.worse.json").mkdir()
    rc = main(["tune", "--controller", "pid", "--cases", "1", "--max-iter", "1", "--horizon", "0.05",
               "--out", str(tmp_path / "w.json")])
    out, err = capsys.readouterr()
    assert rc == 2 and "w.worse.json" in err and "is a folder" in err and "\n" not in err.strip()
    assert "compiling" not in out  # refused before the work
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.worse.json"]


def test_tune_on_horizons_within_the_start_up_says_why_every_start_diverged(tmp_path, capsys):
    """On 10 ms horizons the start-up's error is 87 % of the reference's amplitude there, past
    the divergence envelope, whatever the gains: a horizon problem, not the gains'."""
    rc = main(["tune", "--controller", "pid", "--cases", "1", "--max-iter", "1", "--horizon", "0.01",
               "--out", str(tmp_path / "w.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "every starting point diverged on 0.01 s horizons" in err and "try a longer --horizon" in err
    assert not (tmp_path / "w.json").exists()
