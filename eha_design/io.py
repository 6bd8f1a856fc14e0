"""Small file helpers: atomic writes, so an interrupted run never leaves half a file."""

from __future__ import annotations

import math
import os
import secrets
from contextlib import contextmanager
from pathlib import Path

from .errors import raise_interrupt


def strict_json_data(obj):
    """``obj`` (dicts, lists, tuples, numbers, strings) with every non-finite float made
    ``None``: ``json.dumps`` writes ``Infinity`` and ``NaN`` otherwise, which strict JSON
    readers refuse."""
    if isinstance(obj, dict):
        return {k: strict_json_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json_data(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Named before it is created, so that an interrupt anywhere below, even between the
    # creation and the next line, finds the file to remove. (With mkstemp, a SIGTERM landing
    # as it returned left an empty temporary file: seen once in the interrupt test.)
    tmp = _temp_name(path.parent, f".{path.name}.", ".tmp")
    try:
        _fill(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise
    return path


@contextmanager
def _signals_held():
    """SIGINT and SIGTERM held back while a set of files is renamed into place (microseconds),
    then delivered: the folder holds one whole set. The Python handlers are swapped for a
    recorder, not the signals masked: a mask holds them for this thread only, and another
    (a BLAS pool's) takes them while Python runs its handler here at once."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():  # (handlers live in the main thread)
        yield
        return
    arrived: list[int] = []
    kept = {s: signal.signal(s, lambda signum, frame: arrived.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in kept.items():
            signal.signal(s, handler)
        if arrived:
            signal.raise_signal(arrived[0])


def _into_place(folder: Path, moves, remove) -> None:
    """Remove ``remove`` in ``folder``, then rename each ``(source, target)`` of ``moves`` in
    order, with interrupts held: the folder goes from one whole set to the next."""
    with _signals_held():
        for name in remove:
            _unlink(folder / name)
        for source, target in moves:
            os.replace(source, target)


def write_files(folder: str | Path, files: dict, remove=()) -> list[Path]:
    """Write a set of files into ``folder`` (made if missing) as one step: every file
    (``name -> str or bytes``) to a temporary beside its target first, then all renamed in
    their order (the last one, the set's summary, last), after removing ``remove`` there (an
    earlier set's files that this one does not replace). An interrupt while they are written
    leaves the folder as it was, without the folders this made; the renames take microseconds,
    with interrupts held."""
    folder = Path(folder)
    created = make_folders(folder)
    temps: list[tuple[Path, Path]] = []
    try:
        for name, data in files.items():
            target = folder / name
            tmp = _temp_name(folder, f".{target.name}.", ".tmp")
            temps.append((tmp, target))  # (named before it is created: see atomic_write_bytes)
            _fill(tmp, data.encode("utf-8") if isinstance(data, str) else data)
        _into_place(folder, temps, remove)
    except BaseException:
        for tmp, _ in temps:
            _unlink(tmp)
        remove_folders(created)
        raise
    return [target for _, target in temps]


def staging_folder(folder: str | Path, prefix: str) -> Path:
    """A new hidden folder inside the existing ``folder``, where a set of files that different
    writers make (a forked process draws the figures) is gathered before
    :func:`commit_staged` moves it into place; :func:`discard_staged` takes it back."""
    stage = _temp_name(Path(folder), f".{prefix}.", ".tmp")
    stage.mkdir()
    return stage


def commit_staged(stage: Path, folder: str | Path, names, remove=()) -> None:
    """Move the files ``names`` of ``stage`` into ``folder`` in their order (the set's summary
    last), after removing ``remove`` there (an earlier set's files that this one does not
    replace), and remove ``stage``. Interrupts are held until it is done (microseconds), so
    the folder holds the earlier set or this one, never a mix of both."""
    folder = Path(folder)
    _into_place(folder, [(stage / name, folder / name) for name in names], remove)
    stage.rmdir()


def discard_staged(stage: Path | None) -> None:
    """Remove a :func:`staging_folder` and whatever was written in it."""
    import shutil

    if stage is not None:
        shutil.rmtree(stage, ignore_errors=True)


def _fill(tmp: Path, data: bytes) -> None:
    """Create the new file ``tmp`` (the mode an ordinary open() gives) holding ``data``."""
    fd = _create(tmp, 0o666)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _temp_name(folder: Path, prefix: str, suffix: str) -> Path:
    return folder / f"{prefix}{secrets.token_hex(6)}{suffix}"


def _create(path: Path, mode: int) -> int:
    """A new file (never an existing one) open for writing; ``mode`` less the umask."""
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)


def _unlink(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (as a file or a folder)."""
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def make_folders(folder: str | Path) -> list[Path]:
    """Create ``folder`` and the missing folders above it; returns those created, outermost
    first, for :func:`remove_folders` to take back if the work that needed them is interrupted."""
    folder = Path(os.path.abspath(folder))
    created = []
    for d in reversed([folder, *folder.parents]):  # outermost first
        if not d.exists():
            d.mkdir()
            created.append(d)
    return created


def remove_folders(created: list[Path]) -> None:
    """Remove the folders :func:`make_folders` created, innermost first, where still empty."""
    for d in reversed(created):
        try:
            d.rmdir()
        except OSError:
            pass


def check_writable_folder(folder: Path, what: str) -> None:
    """:class:`~eha_design.errors.OutputError` unless a file can be created in the existing
    ``folder`` (``what`` names the output in the message).

    ``os.access`` alone is not enough (root passes it on a read-only folder, and a
    read-only file system is not in the mode bits); a temporary file created and removed
    is the real test."""
    from .errors import OutputError

    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: cannot write in {folder} (permission denied)")
    probe = _temp_name(Path(folder), ".eha-write-probe.", "")
    try:
        os.close(_create(probe, 0o600))
    except OSError as exc:
        raise OutputError(f"{what}: cannot write in {folder} ({exc.strerror})") from None
    finally:
        _unlink(probe)


def check_parent_chain(path: Path, what: str) -> None:
    """The folders above ``path`` exist or can be created, and the nearest that exists is writable."""
    from .errors import OutputError

    base = _nearest_existing(Path(path).parent)
    if not base.is_dir():
        raise OutputError(f"{what}: {base} is a file, not a folder")
    check_writable_folder(base, what)


def check_output_folder(path: str | Path, what: str) -> Path:
    """``path`` as a Path if a folder of outputs can be written there, else :class:`OutputError`.

    The folder may exist (it must be a writable folder) or not (then its nearest existing
    ancestor must be a writable folder: :func:`atomic_write_bytes` creates the rest).
    ``what`` names the path in the message (e.g. ``"--out run"``). Checked before any work,
    so that a run is not lost for want of a place to put it.
    """
    from .errors import OutputError

    path = Path(path)
    with path_errors(what, path):
        if path.exists():
            if not path.is_dir():
                raise OutputError(f"{what}: exists and is not a folder")
            check_writable_folder(path, what)
        else:
            check_parent_chain(path, what)
    return path


@contextmanager
def path_errors(what: str, path: str | Path | None = None):
    """An OSError of looking at a path itself as one line naming the option (a name longer
    than the file system allows: ``Path.exists`` raises it). With ``path``, its names are
    measured first: below a folder still to be made the file system says ENOENT instead, and
    the run then failed after the work, making folders (seen: ``--out ok/<300 x>/sub``)."""
    from .errors import OutputError

    try:
        if path is not None:
            base = _nearest_existing(Path(os.path.abspath(path)))
            try:
                name_max, path_max = (os.pathconf(base, n) for n in ("PC_NAME_MAX", "PC_PATH_MAX"))
            except (OSError, ValueError):  # (a file system that does not say: the usual limits)
                name_max, path_max = 255, 4096
            long = next((part for part in Path(path).parts if len(os.fsencode(part)) > name_max), None)
            if long is not None:
                raise OutputError(f"{what}: a name in it is {len(os.fsencode(long))} bytes long, longer than "
                                  f"the file system's {name_max}")
            if len(os.fsencode(os.path.abspath(path))) >= path_max:
                raise OutputError(f"{what}: longer than the file system's {path_max} bytes")
        yield
    except OSError as exc:
        raise OutputError(f"{what}: {exc.strerror or exc}") from None


def check_output_file(path: str | Path, what: str) -> Path:
    """``path`` as a Path if a file can be written there atomically, else :class:`OutputError`:
    not a folder, and its folder exists or can be created and is writable (the atomic
    write's temporary file goes beside it)."""
    from .errors import OutputError

    path = Path(path)
    with path_errors(what, path):
        if path.is_dir():
            raise OutputError(f"{what}: is a folder; give a file name")
        check_parent_chain(path, what)
    return path


class ToolProcess:
    """A compiler (or another tool that starts children of its own) run in a process group
    of its own: ``with ToolProcess(cmd, **popen_kwargs) as proc: out, err = proc.communicate()``.

    When the block is left while the group may still run (an interrupt, an error), the whole
    group is stopped, SIGTERM first (gcc's driver removes its temporary files and ends its
    cc1, as and ld), SIGKILL if it lingers. Killing only the driver left its cc1 and as
    running, still writing, after the command had ended. (In its own group the tool does not
    see the terminal's Ctrl-C; the KeyboardInterrupt of this process stops it here.)"""

    def __init__(self, cmd, **kwargs):
        import subprocess

        self.proc = subprocess.Popen(cmd, start_new_session=True, **kwargs)

    def __enter__(self):
        return self.proc

    def __exit__(self, exc_type, exc, tb) -> None:
        import signal
        import subprocess

        if exc_type is None and self.proc.poll() is not None:
            return  # it ended of itself, and its children with it
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass
            os.killpg(self.proc.pid, signal.SIGKILL)  # whatever of the group is left
        except ProcessLookupError:  # the group has ended
            pass
        self.proc.wait()


class Alongside:
    """``fn(*args)`` run in a forked child process while the ``with`` block runs in this one
    (``simulate`` draws its figures while it writes its CSV: two cores, each busy ~1 s), and
    waited for at the block's end; its exception, if any, is raised here. Where there is no
    ``fork``, a single core, or another thread in this process (:meth:`forks`), ``fn`` runs
    here on entering the block, as before.

    ``Alongside(prepare=f)`` forks on entering the block too, and the child runs ``f()`` at
    once (its imports: matplotlib's ~0.6 s then overlap the block's own work), but it gets
    its work later, from :meth:`submit`, when the block has made its arguments. Without a
    fork, ``f`` is not called and :meth:`submit` runs the work here.

    When the block fails or is interrupted, the child is stopped (SIGTERM, which the child
    turns into KeyboardInterrupt, so an atomic write removes its temporary file) and waited
    for, and the block's exception goes on: no process outlives the command."""

    def __init__(self, fn=None, *args, prepare=None) -> None:
        self.job = None if fn is None else (fn, args)
        self.prepare = prepare
        self.proc = self.conn = self.sender = None
        self.submitted = False
        self.send_error: BaseException | None = None

    @staticmethod
    def forks() -> bool:
        """Whether the work goes to a second process here: fork, two cores or more, and this
        process runs one thread (a fork copies only the calling thread, and a lock another
        thread held stays locked in the child: a notebook's kernel, for one, runs several)."""
        import multiprocessing as mp
        import threading

        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        return cores >= 2 and "fork" in mp.get_all_start_methods() and threading.active_count() == 1

    def __enter__(self) -> "Alongside":
        import multiprocessing as mp
        import sys

        if not self.forks():
            if self.job is not None:
                self.submit(self.job[0], *self.job[1])
            return self
        sys.stdout.flush()  # nothing buffered is written twice
        sys.stderr.flush()
        ctx = mp.get_context("fork")
        here, there = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_alongside_child, args=(there, self.prepare), daemon=True)
        self.proc.start()
        there.close()
        self.conn = here
        try:
            here.recv()  # the child's handler is in place: a SIGTERM from now on stops it cleanly
        except BaseException:
            self.__exit__(KeyboardInterrupt, None, None)
            raise
        if self.job is not None:
            self.submit(self.job[0], *self.job[1])
        return self

    def submit(self, fn, *args) -> None:
        """Hand ``fn(*args)`` to the child (once). The arguments are pickled and sent by a
        thread, so that this process goes on while the child still prepares (a pipe holds
        ~64 kB, and a run's trajectory is ~10 MB)."""
        import threading

        if self.submitted:
            raise RuntimeError("Alongside: the work was already submitted")
        self.submitted = True
        if self.proc is None:
            fn(*args)
            return
        self.sender = threading.Thread(target=self._send, args=((fn, args),), daemon=True)
        self.sender.start()

    def _send(self, job) -> None:
        try:
            _send_quietly(self.conn, job)
        except Exception as exc:  # the job does not pickle: raised at the block's end
            self.send_error = exc

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.proc is None:
            return
        failure = None
        try:
            if exc_type is not None:  # the block failed (or was interrupted): stop the child
                _stop_process(self.proc)
                return  # and the block's exception goes on
            if self.sender is not None:
                self.sender.join()
            else:  # nothing was submitted: the child has nothing to do
                _send_quietly(self.conn, None)
            if self.send_error is not None:  # the child never got its work: stop it
                _stop_process(self.proc)
                raise self.send_error
            try:
                failure = self.conn.recv()  # the child's last word: None or its exception
            except EOFError:  # it died without one (killed): its exit status says so below
                pass
            self.proc.join()
        except BaseException:  # interrupted while waiting
            _stop_process(self.proc)
            raise
        finally:
            if self.sender is not None:
                self.sender.join(timeout=1.0)
            self.conn.close()
        if failure is not None:
            raise failure
        if self.proc.exitcode != 0:
            raise RuntimeError(f"the background writer exited with status {self.proc.exitcode}")


def in_parallel(here, there) -> tuple:
    """``(here(), there())``, with ``there()`` run in a forked child process while ``here()``
    runs in this one (``simulate`` and ``report`` draw their figures in two processes, the
    report proves while it simulates); the child's value comes back pickled through a pipe.

    When the child fails (or its value does not pickle), ``there()`` is run again here, to
    raise its own error (or give its value): the child's writes are atomic, so nothing it
    left is half-written. When ``here()`` fails or is interrupted, the child is stopped
    (SIGTERM, which it turns into KeyboardInterrupt, so that an atomic write removes its
    temporary file) and waited for. Where :meth:`Alongside.forks` says no (no ``fork``, one
    core, or another thread running), ``here()`` then ``there()``, in this process."""
    import pickle
    import signal
    import sys

    if not Alongside.forks():
        return here(), there()
    sys.stdout.flush()  # nothing buffered is written twice
    sys.stderr.flush()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its value, or its exit status alone
        status = 1
        try:
            os.close(r)
            signal.signal(signal.SIGTERM, raise_interrupt)
            data = pickle.dumps(there())
            with os.fdopen(w, "wb") as fh:
                fh.write(data)
            status = 0
        except BaseException:
            pass
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(status)  # no teardown of the parent's state copied into it
    os.close(w)
    try:
        with os.fdopen(r, "rb") as fh:
            mine = here()
            data = fh.read()  # to the child's end (before waiting: a value may fill the pipe)
        status = os.waitpid(pid, 0)[1]
    except BaseException:
        _stop_child(pid)
        raise
    if os.waitstatus_to_exitcode(status) != 0:
        return mine, there()
    return mine, pickle.loads(data)


def shared(jobs) -> list:
    """The values of every call of ``jobs``, a sequence of ``(weight, call)``, in their order,
    the calls shared between this process and a forked one (:func:`in_parallel`): heaviest
    first, each to the less loaded of the two by the weights (figures: their measured
    drawing times; validation runs: their simulated durations)."""
    shares: tuple[list, list] = ([], [])
    load = [0.0, 0.0]
    for k in sorted(range(len(jobs)), key=lambda k: -jobs[k][0]):
        side = 0 if load[0] <= load[1] else 1
        shares[side].append(k)
        load[side] += jobs[k][0]

    def run(ks: list) -> list:
        return [jobs[k][1]() for k in ks]

    values: list = [None] * len(jobs)
    for ks, vs in zip(shares, in_parallel(lambda: run(shares[0]), lambda: run(shares[1]))):
        for k, v in zip(ks, vs):
            values[k] = v
    return values


#: How long a stopped child may take to end after SIGTERM [s] (it turns it into
#: KeyboardInterrupt and removes its temporary files: milliseconds) before SIGKILL.
STOP_GRACE_S = 5.0


def _stop_process(proc) -> None:
    """SIGTERM to the ``multiprocessing`` child ``proc``, SIGKILL if it has not ended after
    :data:`STOP_GRACE_S`, and wait for it: a parent never waits forever for a child."""
    proc.terminate()
    proc.join(STOP_GRACE_S)
    if proc.exitcode is None:
        proc.kill()
        proc.join()


def _stop_child(pid: int) -> None:
    """:func:`_stop_process` for the forked child ``pid`` of :func:`in_parallel` (once: it may
    be gone already)."""
    import signal
    import time

    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    deadline, sig = time.monotonic() + STOP_GRACE_S, signal.SIGTERM
    while True:
        try:
            if os.waitpid(pid, os.WNOHANG if sig == signal.SIGTERM else 0)[0]:
                return
            if time.monotonic() > deadline:
                sig = signal.SIGKILL
                os.kill(pid, sig)
            else:
                time.sleep(0.005)
        except ChildProcessError:  # already waited for
            return
        except ProcessLookupError:
            continue
        except KeyboardInterrupt:  # a second Ctrl-C while it stops: still wait, then go on
            continue


def _send_quietly(conn, message) -> None:
    # the child may be gone (stopped because the block failed): then nobody is listening
    try:
        conn.send(message)
    except (OSError, EOFError):
        pass


def _alongside_child(conn, prepare) -> None:
    import signal
    import sys
    import warnings

    working, stopped = [True], [False]

    def stop(signum, frame) -> None:
        # SIGTERM (the parent stopping it) or SIGINT (the terminal's Ctrl-C), whatever handler
        # the parent had: an interrupt while it works, so that an atomic write removes its
        # temporary file on the way out; nothing once the work is over, so that nothing breaks
        # its last word (seen: a stop while the exception was pickled, and a traceback)
        stopped[0] = True
        if working[0]:
            raise_interrupt(signum, frame)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    message, status = None, 0
    try:
        try:
            conn.send("ready")
            if prepare is not None:
                # Its warnings are held until it returns: a stop inside an import that
                # swallows it (matplotlib's ``except Exception`` around mpl_toolkits, seen in
                # CI: "Unable to import Axes3D" on the stderr of a refused input) would
                # otherwise print a warning that belongs to no run. Shown when not stopped.
                with warnings.catch_warnings(record=True) as held:
                    prepare()
                if not stopped[0]:
                    for w in held:
                        warnings.showwarning(w.message, w.category, w.filename, w.lineno, w.file, w.line)
            if stopped[0]:  # the stop's KeyboardInterrupt was swallowed in prepare (seen once
                raise KeyboardInterrupt  # under load: the child then waited for work forever)
            job = conn.recv()
            if job is not None:
                fn, args = job
                fn(*args)
        finally:
            working[0] = False  # (a stop can only land inside the outer try)
    except BaseException as exc:  # handed to the parent, which raises it (if it still listens)
        message, status = exc, 1
    _send_quietly(conn, message)
    conn.close()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)  # no traceback and no teardown here: the parent reports
