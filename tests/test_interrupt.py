"""Compiling runs leave nothing behind, finished or interrupted (SIGINT, SIGTERM)."""

import functools
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env(tmp: Path) -> dict:
    # a private temporary folder: whatever the run leaves there is its own
    return {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def test_a_compiled_run_leaves_no_compiler_files(tmp_path):
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    r = subprocess.run([sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", "pid",
                        "--duration", "0.05", "--out", "o"], cwd=work, env=_env(tmp), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in work.iterdir()) == ["o"]
    assert list(tmp.iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_tune_keeps_the_previous_result_and_leaves_nothing(tmp_path, sig):
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    previous = work / "g.json"
    previous.write_text("the previous result\n")
    p = subprocess.Popen([sys.executable, "-u", "-m", "eha_design", "tune", "--controller", "pid", "--cases", "1",
                          "--horizon", "0.2", "--max-iter", "200", "--out", "g.json"],
                         cwd=work, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = ""
        deadline = time.monotonic() + 600  # a hang guard only: nothing is asserted about time
        while "iter" not in seen and time.monotonic() < deadline and p.poll() is None:
            seen += p.stdout.readline()
        assert "iter" in seen, "the tuner never reached its iterations"
        p.send_signal(sig)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130 and "interrupted" in err and "Traceback" not in err, err[-3000:]
    assert previous.read_text() == "the previous result\n"
    assert sorted(x.name for x in work.iterdir()) == ["g.json"]
    assert list(tmp.iterdir()) == []


def _write_later(path, delay):
    from eha_design.io import atomic_write_text

    time.sleep(delay)
    atomic_write_text(path, "written\n")


def _fail(path):
    raise ValueError(f"cannot write {path}")


def test_alongside_runs_its_work_in_a_second_process_and_waits_for_it(tmp_path):
    from eha_design.io import Alongside

    target = tmp_path / "f.txt"
    with Alongside(_write_later, target, 0.2) as job:
        mine = os.getpid()
    assert target.read_text() == "written\n"
    if job.proc is not None:  # forked (a machine with one core runs it in place)
        assert job.proc.pid != mine and not job.proc.is_alive() and job.proc.exitcode == 0


def test_alongside_raises_the_childs_error_here(tmp_path):
    from eha_design.io import Alongside

    with pytest.raises(ValueError, match="cannot write"):
        with Alongside(_fail, tmp_path / "f.txt"):
            pass


def _record_pid(path):
    # Written whole, then renamed: the parent waits for the file to exist and then stops this
    # process, which a plain write_text could leave with an empty file (seen once under load:
    # int('') in test_in_parallel_stops_the_forked_call_when_this_one_fails).
    path = Path(path)
    part = path.with_name(path.name + ".part")
    part.write_text(str(os.getpid()))
    os.replace(part, path)


def _wait_for(path: Path) -> bool:
    deadline = time.monotonic() + 120  # a hang guard only: nothing is asserted about time
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    return path.exists()


def test_alongside_prepares_at_once_and_runs_the_work_it_is_given_later(tmp_path):
    from eha_design.io import Alongside

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): nothing is prepared ahead")
    marker, target = tmp_path / "prepared", tmp_path / "f.txt"
    with Alongside(prepare=functools.partial(_record_pid, marker)) as job:
        assert _wait_for(marker), "the child never prepared"
        assert not target.exists()  # it waits for its work
        job.submit(_write_later, target, 0.0)
        with pytest.raises(RuntimeError, match="already submitted"):
            job.submit(_write_later, target, 0.0)
    assert target.read_text() == "written\n"
    assert int(marker.read_text()) == job.proc.pid != os.getpid()
    assert not job.proc.is_alive() and job.proc.exitcode == 0


#: A command that runs Alongside with a preparation like matplotlib's import of mpl_toolkits: it
#: swallows the stop's interrupt and warns instead (``except Exception`` there). In a process of
#: its own: pytest records the warnings of its own process (and of a child forked from it).
_STOPPED_WHILE_PREPARING = r"""
import os, sys, time, warnings
from pathlib import Path
from eha_design.io import Alongside

marker = Path(sys.argv[1])

def swallowing():
    marker.write_text(str(os.getpid()))
    try:
        time.sleep(60)  # the stop lands here (a hang guard: nothing waits for it)
    except KeyboardInterrupt:
        warnings.warn("prepared after the stop: belongs to no run")

def warning():
    warnings.warn("a warning of the preparation itself")

if not Alongside.forks():
    print("no fork")
    sys.exit(0)
try:
    with Alongside(prepare=swallowing) as job:
        while not marker.exists():
            time.sleep(0.01)
        raise ValueError("input refused")  # the block fails: the child is stopped while preparing
except ValueError:
    pass
assert not job.proc.is_alive()
with Alongside(prepare=warning):  # not stopped: its warning is shown
    pass
"""


def test_alongside_shows_its_preparations_warnings_unless_it_was_stopped(tmp_path):
    r = subprocess.run([sys.executable, "-W", "default", "-c", _STOPPED_WHILE_PREPARING, str(tmp_path / "m")],
                       capture_output=True, text=True, timeout=300)  # a hang guard only
    assert r.returncode == 0, r.stderr
    if r.stdout.strip() == "no fork":
        pytest.skip("one core here (or no fork): nothing is prepared ahead")
    assert "belongs to no run" not in r.stderr
    assert "a warning of the preparation itself" in r.stderr


def test_alongside_given_no_work_ends_its_child_cleanly(tmp_path):
    from eha_design.io import Alongside

    with Alongside(prepare=functools.partial(_record_pid, tmp_path / "prepared")) as job:
        pass
    if job.proc is not None:
        assert not job.proc.is_alive() and job.proc.exitcode == 0
        assert sorted(p.name for p in tmp_path.iterdir()) == ["prepared"]


def test_alongside_raises_the_error_of_the_work_it_was_given(tmp_path):
    from eha_design.io import Alongside

    with pytest.raises(ValueError, match="cannot write"):
        with Alongside(prepare=functools.partial(_record_pid, tmp_path / "prepared")) as job:
            job.submit(_fail, tmp_path / "f.txt")


def test_alongside_raises_here_when_its_work_cannot_be_sent(tmp_path):
    from eha_design.io import Alongside

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): the work runs in place, nothing is sent")
    with pytest.raises(Exception, match="pickle|lambda"):
        with Alongside(prepare=functools.partial(_record_pid, tmp_path / "prepared")) as job:
            job.submit(lambda: None)  # a lambda does not pickle: the child never gets it
    assert not job.proc.is_alive()


def test_alongside_without_a_fork_prepares_nothing_and_works_in_place(tmp_path, monkeypatch):
    from eha_design.io import Alongside

    monkeypatch.setattr(Alongside, "forks", staticmethod(lambda: False))
    marker, target = tmp_path / "prepared", tmp_path / "f.txt"
    with Alongside(prepare=functools.partial(_record_pid, marker)) as job:
        job.submit(_write_later, target, 0.0)
        assert target.read_text() == "written\n"  # at once, here
    assert job.proc is None and not marker.exists()


def _append_pid(path):
    with open(path, "a") as fh:
        fh.write(f"{os.getpid()}\n")


def _append_pid_and_fail(path):
    _append_pid(path)
    raise ValueError("cannot draw")


def test_in_parallel_runs_the_second_call_in_a_forked_process(tmp_path):
    from eha_design.io import Alongside, in_parallel

    here, there = tmp_path / "here", tmp_path / "there"
    in_parallel(functools.partial(_append_pid, here), functools.partial(_append_pid, there))
    assert here.read_text() == f"{os.getpid()}\n"
    pids = there.read_text().split()
    assert len(pids) == 1
    assert (int(pids[0]) != os.getpid()) == Alongside.forks()


def test_in_parallel_raises_here_the_error_of_the_forked_call(tmp_path):
    from eha_design.io import Alongside, in_parallel

    there = tmp_path / "there"
    with pytest.raises(ValueError, match="cannot draw"):
        in_parallel(lambda: None, functools.partial(_append_pid_and_fail, there))
    # the child failed, then the call ran again here, which raised its own error
    tries = [int(p) for p in there.read_text().split()]
    assert tries[-1] == os.getpid() and len(tries) == (2 if Alongside.forks() else 1)


def _large_value():
    return os.getpid(), list(range(100_000))  # ~0.5 MB pickled: more than a pipe holds


def test_in_parallel_returns_both_values_even_one_larger_than_a_pipe():
    from eha_design.io import Alongside, in_parallel

    mine, (pid, big) = in_parallel(lambda: "here", _large_value)
    assert mine == "here" and big == list(range(100_000))
    assert (pid != os.getpid()) == Alongside.forks()


def test_in_parallel_gives_a_value_that_does_not_pickle_from_a_second_try_here():
    from eha_design.io import in_parallel

    mine, value = in_parallel(lambda: 1, lambda: (os.getpid(), lambda: None))  # a lambda does not pickle
    assert mine == 1 and value[0] == os.getpid() and callable(value[1])


def test_in_parallel_without_a_fork_runs_both_here_in_order(tmp_path, monkeypatch):
    from eha_design.io import Alongside, in_parallel, shared

    monkeypatch.setattr(Alongside, "forks", staticmethod(lambda: False))
    order = []
    assert in_parallel(lambda: order.append("here") or 1, lambda: order.append("there") or 2) == (1, 2)
    assert order == ["here", "there"]
    # shared: the values in the jobs' order, whichever process ran each
    assert shared([(1.0, lambda: "a"), (3.0, lambda: os.getpid()), (2.0, lambda: "c")]) == ["a", os.getpid(), "c"]


def test_shared_gives_each_value_in_its_jobs_place_heaviest_first_here():
    from eha_design.io import Alongside, shared

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): everything runs here")
    got = shared([(1.0, os.getpid), (3.0, os.getpid), (2.0, os.getpid)])
    # the heaviest here; the next to the other process, and the lightest too (3 > 2)
    assert got[1] == os.getpid() and got[0] == got[2] != os.getpid()


def test_in_parallel_does_not_fork_a_process_that_runs_another_thread():
    # (a fork copies only this thread; a lock another one holds would stay locked in the child)
    import threading

    from eha_design.io import in_parallel

    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        assert in_parallel(os.getpid, os.getpid) == (os.getpid(), os.getpid())
    finally:
        release.set()
        other.join()


def _swallowing_prepare(marker):
    Path(marker).write_text(str(os.getpid()))
    try:
        time.sleep(60)
    except KeyboardInterrupt:  # swallowed, as code deep in an import may (seen once under load:
        pass  # the child then waited for work forever, and its parent for it)


def test_alongside_child_whose_stop_was_swallowed_still_ends(tmp_path):
    from eha_design.io import Alongside

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): nothing is prepared ahead")
    marker = tmp_path / "prepared"
    with pytest.raises(KeyError):
        with Alongside(prepare=functools.partial(_swallowing_prepare, marker)) as job:
            assert _wait_for(marker)
            time.sleep(0.2)  # into its sleep, where the stop is swallowed (not a timing assertion)
            raise KeyError("bad input, found while the child prepared")
    # it ended of itself (the stop remembered), not by the parent's last-resort SIGKILL
    assert not job.proc.is_alive() and job.proc.exitcode == 1


def _deaf(marker):
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    Path(marker).write_text(str(os.getpid()))
    time.sleep(60)


def test_in_parallel_kills_a_child_that_ignores_its_stop(tmp_path, monkeypatch):
    from eha_design import io
    from eha_design.io import Alongside, in_parallel

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): nothing runs alongside")
    monkeypatch.setattr(io, "STOP_GRACE_S", 0.5)
    marker = tmp_path / "started"
    with pytest.raises(KeyError):
        in_parallel(functools.partial(_fail_when_the_child_has_started, marker), functools.partial(_deaf, marker))
    with pytest.raises(ProcessLookupError):  # killed and reaped
        os.kill(int(marker.read_text()), 0)


def _fail_when_the_child_has_started(marker):
    assert _wait_for(marker), "the child never started"
    raise KeyError("failed here while the child worked")


def test_in_parallel_stops_the_forked_call_when_this_one_fails(tmp_path):
    from eha_design.io import Alongside, in_parallel

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): nothing runs alongside")
    marker, target = tmp_path / "started", tmp_path / "f.txt"

    def there():
        _record_pid(marker)
        _write_later(target, 30.0)  # interrupted in its sleep: writes nothing

    with pytest.raises(KeyError):
        in_parallel(functools.partial(_fail_when_the_child_has_started, marker), there)
    with pytest.raises(ProcessLookupError):  # stopped and waited for: no such process now
        os.kill(int(marker.read_text()), 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["started"]


def test_alongside_stops_a_preparing_child_when_the_block_fails(tmp_path):
    from eha_design.io import Alongside

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): nothing is prepared ahead")
    marker = tmp_path / "prepared"
    with pytest.raises(KeyError):
        with Alongside(prepare=functools.partial(_record_pid, marker)) as job:
            assert _wait_for(marker)
            raise KeyError("bad input, found before the work was made")
    assert job.proc is not None and not job.proc.is_alive()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prepared"]


def test_alongside_stops_its_child_when_the_block_fails(tmp_path):
    from eha_design.io import Alongside

    if not Alongside.forks():
        pytest.skip("one core here (or no fork): the work runs in place, before the block")
    target = tmp_path / "f.txt"
    with pytest.raises(KeyError):
        with Alongside(_write_later, target, 30.0) as job:
            raise KeyError("the block failed")
    assert job.proc is not None and not job.proc.is_alive()
    assert list(tmp_path.iterdir()) == []  # the child never wrote, and left no temporary file


def _processes_in(folder: Path) -> list[int]:
    """The processes whose working directory is ``folder`` (Linux's /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and Path(os.readlink(d / "cwd")) == folder:
                out.append(int(d.name))
        except OSError:
            pass
    return out


@pytest.mark.skipif(not Path("/proc/self/cwd").exists(), reason="needs /proc")
@pytest.mark.parametrize("sig, group", [(signal.SIGTERM, False), (signal.SIGINT, False), (signal.SIGINT, True)],
                         ids=["SIGTERM", "SIGINT", "Ctrl-C"])
def test_an_interrupted_simulate_leaves_its_previous_files_whole_and_nothing_else(tmp_path, sig, group):
    """Interrupted while it writes (the figures in a second process, the CSV in this one):
    every file in the folder is whole, no temporary file is left, no process stays, and
    nothing prints a traceback. ``Ctrl-C``: as a terminal sends it, to the whole process
    group, so both processes are interrupted at once (a traceback from the second process
    in 9 of 20 tries before it was mended)."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    cmd = [sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", "vdc",
           "--reproducible", "--out", "o"]
    first = subprocess.run(cmd, cwd=work, env=_env(tmp), capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-2000:]
    # --reproducible: a finished run writes these very bytes again, so "whole" is "the same"
    before = {p.name: p.read_bytes() for p in (work / "o").iterdir()}
    codes = []
    for delay in (1.0, 2.0, 3.0, 4.0):  # into the writing of the files, wherever it is on this machine
        p = subprocess.Popen(cmd, cwd=work, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=group)
        try:
            time.sleep(delay)
            if group:
                os.killpg(p.pid, sig)
            else:
                p.send_signal(sig)
            _, err = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
        codes.append(p.returncode)
        # finished, interrupted, or (a signal before the CLI's handlers are in place, on a
        # slow start) ended by the signal itself before it wrote anything
        assert p.returncode in (0, 130, -sig) and "Traceback" not in err, err[-3000:]
        assert {q.name: q.read_bytes() for q in (work / "o").iterdir()} == before
        assert _processes_in(work) == []
    assert 130 in codes  # at least one of them was interrupted
    assert list(tmp.iterdir()) == []


def _interrupted_at(delay: float, cmd: list, work: Path, tmp: Path) -> int:
    """``cmd`` run in ``work``, Ctrl-C'd after ``delay`` s (its process group): its status,
    checked to be a clean end (finished, or interrupted without a traceback)."""
    p = subprocess.Popen(cmd, cwd=work, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        time.sleep(delay)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode in (0, 130, -signal.SIGINT) and "Traceback" not in err, err[-3000:]
    return p.returncode


@pytest.mark.skipif(not Path("/proc/self/cwd").exists(), reason="needs /proc")
def test_an_interrupted_simulate_into_a_new_folder_leaves_no_folder(tmp_path):
    """Ctrl-C into a run whose --out did not exist: the folders it made are taken back, files
    and all (a finished run leaves them complete, metrics.json last)."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    cmd = [sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", "vdc", "--out", "new/o"]
    warm = subprocess.run(cmd[:-1] + ["warm"], cwd=work, env=_env(tmp), capture_output=True, text=True, timeout=900)
    assert warm.returncode == 0, warm.stderr[-2000:]
    codes = []
    for delay in (0.5, 1.0, 1.5, 2.0, 3.0):  # into the build, the run or the writing, wherever it is
        rc = _interrupted_at(delay, cmd, work, tmp)
        codes.append(rc)
        if rc == 0:
            assert (work / "new" / "o" / "metrics.json").is_file()
            shutil.rmtree(work / "new")
        assert not (work / "new").exists(), sorted(str(q) for q in (work / "new").rglob("*"))
        assert _processes_in(work) == []
    assert 130 in codes  # at least one of them was interrupted


def test_an_interrupt_while_the_command_line_is_built_is_an_interrupt(monkeypatch, capsys):
    # building the parser imports CasADi (~0.25 s of a command's start): a Ctrl-C then gets
    # the command's answer, not Python's traceback
    import eha_design.cli as cli

    def interrupted_build():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted_build)
    assert cli.main(["simulate"]) == cli.INTERRUPTED
    assert capsys.readouterr().err == "eha-design: interrupted\n"


def _workers_of(session: int) -> list[int]:
    """The processes that multiprocessing spawned in ``session`` (Linux's /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            if not d.name.isdigit():
                continue
            stat = (d / "stat").read_text()
            sid = int(stat[stat.rindex(")") + 2:].split()[3])
            if sid == session and b"multiprocessing.spawn" in (d / "cmdline").read_bytes():
                out.append(int(d.name))
        except (OSError, ValueError, IndexError):
            pass
    return out


@pytest.mark.skipif(not Path("/proc/self/cwd").exists(), reason="needs /proc")
def test_a_signal_inside_the_unraisable_hook_is_sent_again_once_the_hook_returns(monkeypatch, capsys):
    """Seen in CI: a Ctrl-C to the process group was swallowed in a forked child's finalizer,
    and the parent's SIGTERM landed while the child's hook reported it; raised there, Python
    printed "Exception ignored in sys.unraisablehook" and a traceback. The handler notes it,
    the hook ends its report, and the interrupt comes once the hook has returned."""
    from eha_design import errors

    reported, after = [], []

    def report(info):  # Python's own report, here in Python: the signal lands inside the hook
        signal.raise_signal(signal.SIGINT)
        for _ in range(1000):  # (a handler runs between bytecodes)
            pass
        reported.append(info.exc_type)

    class Faulty:
        def __del__(self):
            raise ValueError("from a finalizer")

    monkeypatch.setattr(sys, "__unraisablehook__", report)
    monkeypatch.setattr(sys, "unraisablehook", errors.unraisable_hook)
    previous = signal.signal(signal.SIGINT, errors.raise_interrupt)
    errors.clear_interrupt()
    try:
        with pytest.raises(KeyboardInterrupt):
            Faulty()  # freed at once: the hook reports its error, and the signal lands in it
            after.append((list(reported), errors.interrupted()))
            time.sleep(10)  # the signal again, once the hook has returned
    finally:
        signal.signal(signal.SIGINT, previous)
        errors.clear_interrupt()
    assert after == [([ValueError], True)]  # not raised in the hook, which ended its report
    assert "unraisablehook" not in capsys.readouterr().err


def test_ctrl_c_into_a_campaign_stops_it_cleanly_with_its_workers(tmp_path):
    """A terminal's Ctrl-C reaches the whole process group, Dask's workers too. One as the
    workers start (they are spawned, and import) is ignored: they ignore it for good, and so
    does this process until they are up (before, each worker died of it mid-import with a
    traceback, and multiprocessing warned of leaked semaphores). One once the campaign runs
    stops it: status 130, no traceback, no warning, no process left."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    cmd = [sys.executable, "-u", "-m", "eha_design", "montecarlo", "--case", "1", "--controller", "pid",
           "--samples", "400", "--duration", "0.2", "--out", "mc"]
    p = subprocess.Popen(cmd, cwd=work, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)
    seen = []
    try:
        deadline = time.monotonic() + 600  # a hang guard only: nothing is asserted about time
        while time.monotonic() < deadline and p.poll() is None:
            line = p.stdout.readline()
            seen.append(line)
            if line.startswith("montecarlo:"):  # the cluster starts: wait for its first worker
                while not _workers_of(p.pid) and time.monotonic() < deadline and p.poll() is None:
                    time.sleep(0.005)
                time.sleep(0.5)  # into the workers' imports (the old code: a traceback 4 times of 4)
                os.killpg(p.pid, signal.SIGINT)
            if line.startswith("chunk 1/"):  # it runs
                os.killpg(p.pid, signal.SIGINT)
                break
        rest, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    text = "".join(seen) + rest
    assert p.returncode == 130 and "interrupted" in text, text[-3000:]
    assert "Traceback" not in text and "leaked" not in text, text[-3000:]  # (multiprocessing's semaphores)
    assert _processes_in(work) == []
    assert list(tmp.iterdir()) == []


@pytest.mark.skipif(not Path("/proc/self/cwd").exists(), reason="needs /proc")
def test_an_interrupted_simulate_into_an_earlier_runs_folder_leaves_one_run_whole(tmp_path):
    """Ctrl-C into a second run into the folder of a first: the folder holds the first run
    whole or the second whole, never a mix (it held the second's CSV beside the first's
    metrics.json, seen in 3 of 6 tries at 1.65 s), a user's own file untouched, nothing hidden
    left behind."""
    import json

    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    out = work / "o"
    base = [sys.executable, "-m", "eha_design", "simulate", "--case", "2", "--controller", "vdc", "--out", "o"]
    first = subprocess.run(base, cwd=work, env=_env(tmp), capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-2000:]
    (out / "notes.txt").write_text("mine")
    before = {q.name: q.read_bytes() for q in out.iterdir()}
    codes = []
    for delay in (0.5, 0.8, 1.0, 1.2, 1.5, 2.0):  # into the build, the run or the writing, wherever it is
        codes.append(_interrupted_at(delay, base + ["--noise-seed", "3"], work, tmp))
        now = {q.name: q.read_bytes() for q in out.iterdir()}
        assert now["notes.txt"] == b"mine" and not [n for n in now if n.startswith(".")], sorted(now)
        report = json.loads(now["metrics.json"])
        if report["seed"] == 0:  # the first run, every file as it was
            assert now == before, sorted(n for n in now if now[n] != before.get(n))
        else:  # the second, whole: the files it lists and no other of a run's
            assert report["seed"] == 3 and set(report["files"]) | {"notes.txt"} == set(now)
            assert now["trajectory.csv"] != before["trajectory.csv"]
        shutil.rmtree(out)  # the first run's folder again, for the next try
        out.mkdir()
        for name, data in before.items():
            (out / name).write_bytes(data)
        assert _processes_in(work) == []
    assert 130 in codes  # at least one of them was interrupted


@pytest.mark.skipif(not Path("/proc/self/cwd").exists(), reason="needs /proc")
def test_an_export_interrupted_in_its_check_is_taken_back(tmp_path):
    """Ctrl-C while ``export --check`` builds and replays: no folder is left (it left the
    sources without their check, and the same command then refused the non-empty --out)."""
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    cmd = [sys.executable, "-m", "eha_design", "export", "--gains", str(ROOT / "eha_design" / "data" / "vdc_tuned.json"),
           "--target", "c", "--cases", "1", "--duration", "0.2", "--out", "new/exp", "--check"]
    for delay in (0.0, 0.1, 0.3):
        p = subprocess.Popen(cmd, cwd=work, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True)
        try:
            for line in iter(p.stderr.readline, ""):  # the stage's line is printed as it starts
                if "building and replaying" in line:
                    time.sleep(delay)
                    os.killpg(p.pid, signal.SIGINT)
                    break
            else:
                raise AssertionError("the export never reached its check")
            p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
        assert p.returncode in (0, 130, -signal.SIGINT)
        if p.returncode == 0:
            shutil.rmtree(work / "new")
        assert not (work / "new").exists(), sorted(str(q) for q in (work / "new").rglob("*"))
        assert list(tmp.iterdir()) == [] and _processes_in(work) == []
