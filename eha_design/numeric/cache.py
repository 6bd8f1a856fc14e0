"""On-disk cache of what costs seconds to make and never changes for the same inputs: CasADi
functions compiled by the C compiler (:func:`compiled`) and serialised generated functions
(:func:`stored`).

Where: ``platformdirs.user_cache_dir("eha_design")``, or ``$EHA_DESIGN_CACHE_DIR``. Off with
``EHA_DESIGN_NO_CACHE=1`` or ``--no-cache`` (:func:`disable`); an unwritable folder is a
one-line warning and a run without the cache, never an error.

Compiled entries are keyed by a hash of the generated C code (so the same function is the
same entry whoever built it), the compiler and its version, the flags and CasADi's version.
An entry is a folder ``jit/<name>-<key>/`` holding ``lib.so`` and ``meta.json`` (the
library's SHA-256). Loading checks the checksum, loads the library with
:func:`casadi.external` and compares it on a fixed input with the uncompiled function: a
corrupt or foreign entry is removed and rebuilt. Every entry is made in a private folder
inside the cache folder (``tmp/``) and renamed into place with ``os.replace``, so a second
process or a Ctrl-C never sees or leaves half an entry; the compiler's own temporary files
go there too, never to ``$TMPDIR`` or the working directory.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from ..io import ToolProcess

#: Compiler flags of a library that carries derivatives (the tuner's loop). Measured on the
#: VDC's tuning loop (3303 instructions): -O3 compiled in 12.8 s and gave bit-equal results,
#: ~20 % faster forward terms and no measurable gain in the gradient sweeps, which are 85 %
#: of an iteration (their cost is not the compiled step's arithmetic); so -O1, the shorter compile.
FLAGS = ("-O1",)
#: Compiler flags of a forward-only per-sample function (the simulation's loop step); no
#: -ffast-math and no -march, so the arithmetic is IEEE-exact like at -O1 (bit-identical runs).
FORWARD_FLAGS = ("-O3",)

ENV_DIR = "EHA_DESIGN_CACHE_DIR"
ENV_OFF = "EHA_DESIGN_NO_CACHE"
#: A compile that takes longer than this [s] is announced on stderr (and its end too).
PROGRESS_AFTER_S = 1.0
#: Private build folders older than this [s] are a killed run's leftovers and are swept.
STALE_TMP_S = 3600.0

_state = {"disabled": False, "warned": set()}
#: Compiler invocations of this process (tests read it to tell a hit from a miss).
COMPILES = [0]


def disable() -> None:
    """Run this process without the cache (``--no-cache``)."""
    _state["disabled"] = True


def enabled() -> bool:
    return not _state["disabled"] and os.environ.get(ENV_OFF, "").strip() in ("", "0")


def _warn(message: str, once: bool = False) -> None:
    if not (once and message in _state["warned"]):
        _state["warned"].add(message)
        print(f"eha-design: warning: {message}", file=sys.stderr)


def cache_root() -> Path | None:
    """The cache folder, created if needed; ``None`` when the cache is off or unusable."""
    if not enabled():
        return None
    path = os.environ.get(ENV_DIR, "").strip()
    if not path:
        import platformdirs

        path = platformdirs.user_cache_dir("eha_design")
    root = Path(path).expanduser()
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe.", dir=root)  # os.access lies for root
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        _warn(f"cache folder {root} is not usable ({exc.strerror or exc}); running without the cache", once=True)
        return None
    return root


@lru_cache(maxsize=None)
def compiler() -> str | None:
    """The C compiler (``$CC``, else ``cc`` or ``gcc`` on the path), or ``None``."""
    for name in (os.environ.get("CC", ""), "cc", "gcc"):
        found = shutil.which(name) if name else None
        if found:
            return found
    return None


@lru_cache(maxsize=None)
def _compiler_id(cc: str) -> str:
    """The compiler's path and version line: another compiler makes another library."""
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return f"{cc} {out.splitlines()[0] if out else '?'}"


def generated_code(f: ca.Function, derivatives: bool = False, companions: tuple = ()) -> str:
    """The C code of ``f`` (with its Jacobian sparsity, so a loaded library tells CasADi the
    same structure as ``f``; with ``derivatives`` also its first forward and reverse
    derivatives, which the tuner's gradients call), and of each of ``companions``: functions
    built on ``f`` (a loop over it) that live in the same library."""
    cg = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
    cg.add(f, True)
    if derivatives:
        cg.add(f.forward(1))
        cg.add(f.reverse(1))
        # the tuner's two gradients (objective and constraint) in one sweep: one call per
        # step that recomputes the step once, not a call per direction
        cg.add(f.reverse(2))
    for c in companions:
        cg.add(c)
        if derivatives:  # a loop over f that is differentiated too (the tuner's chunk)
            cg.add(c.forward(1))
            cg.add(c.reverse(1))
            cg.add(c.reverse(2))
    return cg.dump()


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _spot_input(f: ca.Function) -> list[np.ndarray]:
    # a fixed, unremarkable input: positive, distinct, not a special point of any function
    return [0.5 + 0.01 * np.arange(f.nnz_in(i), dtype=float) for i in range(f.n_in())]


def _agrees(lib: ca.Function, f: ca.Function) -> bool:
    """Whether ``lib`` gives ``f``'s outputs on the fixed input (the same code: equal but for
    the last bits a compiler may choose differently)."""
    args = _spot_input(f)
    try:
        got, want = lib.call(args), f.call(args)
    except RuntimeError:
        return False
    return all(np.allclose(np.asarray(ca.densify(a)), np.asarray(ca.densify(b)), rtol=1e-9, atol=1e-300,
                           equal_nan=True) for a, b in zip(got, want))


def _remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _load_entry(entry: Path, f: ca.Function, companions: tuple = (), c_symbols: tuple = ()) -> list | None:
    """The entry's functions (``f``'s, then its companions', then the ctypes functions named
    ``c_symbols``), or ``None`` (missing, or bad: then removed)."""
    if not entry.is_dir():
        return None
    try:
        meta = json.loads((entry / "meta.json").read_text())
        lib = entry / "lib.so"
        if meta.get("sha256") != _sha256_file(lib):
            raise ValueError("checksum mismatch")
        fn = ca.external(meta["name"], str(lib))
        if not _agrees(fn, f):
            raise ValueError("spot check failed")
        return [fn] + [ca.external(c.name(), str(lib)) for c in companions] + _c_functions(lib, c_symbols)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, AttributeError) as exc:
        _warn(f"cache entry {entry.name} is corrupt or stale ({exc}); rebuilding it")
        _remove(entry)
        return None


def _compile(src_text: str, folder: Path, label: str, n_instr: int | None, flags: tuple[str, ...]) -> Path:
    """Compile ``src_text`` into ``folder/lib.so``; the compiler's temporary files stay in
    ``folder``. A long compile is announced; an interrupt kills the compiler."""
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    src, lib = folder / "code.c", folder / "lib.so"
    src.write_text(src_text)
    cmd = [cc, *flags, "-pipe", "-fPIC", "-shared", str(src), "-o", str(lib), "-lm"]
    t0 = time.perf_counter()
    COMPILES[0] += 1
    announced = False
    # an interrupt stops the compiler's whole process group (cc1 and as too, not only gcc)
    with ToolProcess(cmd, cwd=folder, env={**os.environ, "TMPDIR": str(folder)},
                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        try:
            out, err = proc.communicate(timeout=PROGRESS_AFTER_S)
        except subprocess.TimeoutExpired:
            size = f" ({n_instr} instructions)" if n_instr is not None else ""
            print(f"compiling {label}{size} ...", file=sys.stderr, flush=True)
            announced = True
            out, err = proc.communicate()
    if proc.returncode != 0:
        why = err.strip()[-2000:] or f"{cc} exited with status {proc.returncode} and said nothing"
        raise RuntimeError(f"compiling {label} failed: {why}")
    if announced:
        print(f"compiling {label}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    src.unlink()
    return lib


def _instructions(f: ca.Function) -> int | None:
    try:
        return int(f.n_instructions())
    except RuntimeError:
        return None


def compiled(f: ca.Function, flags: tuple[str, ...] = FLAGS, derivatives: bool = False) -> ca.Function:
    """``f`` compiled by the C compiler and loaded as a :func:`casadi.external` (the same code,
    so the same numbers as ``f`` in CasADi's virtual machine), from the cache when it holds it.

    ``derivatives``: the library holds ``f``'s first forward and reverse derivatives too
    (what gradients through it call). Raises ``RuntimeError`` without a C compiler.

    Meant for per-sample functions (a loop step, a controller step): the load check compares
    ``f`` and the library on one fixed input to 1e-9, and a chunk of many closed-loop samples
    started there diverges and amplifies last-bit differences past it (measured on the
    Monte-Carlo batch, which therefore compiles with CasADi's own JIT, :mod:`eha_design.sim.batch`).
    A loop over such a function goes in the same library: :func:`compiled_chunk`.
    """
    return _compiled(f, flags, derivatives)[0]


def compiled_chunk(step: ca.Function, n: int, flags: tuple[str, ...] = FLAGS,
                   derivatives: bool = False, chunk: ca.Function | None = None) -> tuple[ca.Function, ca.Function]:
    """``step`` and ``step.mapaccum(n)`` (named ``<step>_chunk``) compiled into one library,
    as :func:`compiled` (``derivatives``: both with their first derivatives). The loop over
    ``n`` samples then runs in C, where CasADi's virtual machine calling the compiled step
    sample after sample costs about as much as the step itself (measured: 6.1 us a sample
    against 3.1 us for the step in C, closed-loop VDC). The load check is the step's: the
    chunk calls that same code (a multi-step chunk on the check's arbitrary input can drift
    apart in the last bits, where the step does not). ``chunk``: another loop of ``n`` samples
    over ``step`` in place of the plain ``mapaccum`` (the tuner's returns only what it scores)."""
    if chunk is None:
        chunk = step.mapaccum(f"{step.name()}_chunk", int(n))
    fn, loop = _compiled(step, flags, derivatives, (chunk,))
    return fn, loop


def _c_functions(lib: Path, names: tuple) -> list:
    """The ctypes functions ``names`` of ``lib`` (each keeps the library loaded)."""
    if not names:
        return []
    handle = ctypes.CDLL(str(lib))
    return [getattr(handle, n) for n in names]


def compiled_with_c(f: ca.Function, flags: tuple[str, ...], companions: tuple = (), c_code: str = "",
                    c_symbols: tuple[str, ...] = ()) -> list:
    """``f`` and its ``companions`` compiled as :func:`compiled_chunk` does, with the C source
    ``c_code`` after their generated code (it may call them by name) in the same library, whose
    functions ``c_symbols`` come back as ctypes functions after the CasADi ones."""
    return _compiled(f, flags, False, companions, c_code, c_symbols)


def _compiled(f: ca.Function, flags: tuple[str, ...], derivatives: bool, companions: tuple = (),
              c_code: str = "", c_symbols: tuple = ()) -> list:
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    code = generated_code(f, derivatives, companions) + c_code
    key = hashlib.sha256("\0".join([code, _compiler_id(cc), " ".join(flags), ca.__version__,
                                    sys.platform]).encode()).hexdigest()[:32]
    label = f"{f.name()}_{key[:8]}"
    root = cache_root()
    if root is None:
        # No cache: a private folder, removed as soon as the library is loaded (a loaded
        # library needs no file).
        folder = Path(tempfile.mkdtemp(prefix="eha_design_jit_"))
        try:
            lib = str(_compile(code, folder, label, _instructions(f), flags))
            return ([_checked(ca.external(f.name(), lib), f)] + [ca.external(c.name(), lib) for c in companions]
                    + _c_functions(Path(lib), c_symbols))
        finally:
            _remove(folder)
    entry = root / "jit" / f"{f.name()}-{key}"
    hit = _load_entry(entry, f, companions, c_symbols)
    if hit is not None:
        return hit
    tmp_root = root / "tmp"
    tmp_root.mkdir(exist_ok=True)
    _sweep(tmp_root)
    folder = Path(tempfile.mkdtemp(prefix="build-", dir=tmp_root))
    try:
        build = folder / "entry"
        build.mkdir()
        lib = _compile(code, build, label, _instructions(f), flags)
        meta = {"name": f.name(), "sha256": _sha256_file(lib), "flags": list(flags), "casadi": ca.__version__,
                "compiler": _compiler_id(cc), "derivatives": derivatives, "instructions": _instructions(f),
                "companions": [c.name() for c in companions]}
        (build / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
        entry.parent.mkdir(exist_ok=True)
        try:
            os.replace(build, entry)
        except OSError:
            pass  # another process put the same entry in place first: it is used below
    finally:
        _remove(folder)
    hit = _load_entry(entry, f, companions, c_symbols)
    if hit is None:
        raise RuntimeError(f"the cache entry {entry} just built does not load")
    return hit


def _checked(fn: ca.Function, f: ca.Function) -> ca.Function:
    if not _agrees(fn, f):
        raise RuntimeError(f"the compiled {f.name()} disagrees with the uncompiled function")
    return fn


def _sweep(tmp_root: Path) -> None:
    """Remove the private build folders a killed process left (older than an hour)."""
    now = time.time()
    for p in tmp_root.iterdir():
        try:
            if now - p.stat().st_mtime > STALE_TMP_S:
                _remove(p)
        except OSError:
            pass


# --- serialised functions -------------------------------------------------------------------
#: The package files the stored functions are generated from (relative to the package).
GENERATING_SOURCES = ("numeric/*.py", "vdc/*.py", "plant/*.py", "data/design_*.toml")


@lru_cache(maxsize=None)
def generator_digest() -> str:
    """The part of every stored function's key that names what generated it: a hash of
    :data:`GENERATING_SOURCES` and the SymPy version (read once per process: a process's
    sources do not change under it)."""
    from importlib import metadata

    return source_digest(*GENERATING_SOURCES) + "-sympy" + metadata.version("sympy")


def source_digest(*patterns: str) -> str:
    """A hash of the package's files matching ``patterns`` (relative to the package folder):
    part of a key when those files generate what is stored."""
    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pattern in patterns:
        for p in sorted(pkg.glob(pattern)):
            h.update(str(p.relative_to(pkg)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def stored(kind: str, key_parts: list[str], build):
    """``build()``'s result, a JSON-able dict whose values may be CasADi functions, from the
    cache when it holds it under ``key_parts`` (each a string), else built and stored.

    Functions are stored with :meth:`casadi.Function.serialize` and come back equal (the same
    expression graph). A corrupt entry is removed and rebuilt; no cache: built each time.
    """
    root = cache_root()
    if root is None:
        return build()
    key = hashlib.sha256("\0".join([kind, ca.__version__, *key_parts]).encode()).hexdigest()[:32]
    path = root / "stored" / f"{kind}-{key}.json"
    if path.is_file():
        try:
            digest, _, text = path.read_text().partition("\n")
            # checked before deserialising: CasADi need not survive garbage
            if hashlib.sha256(text.encode()).hexdigest() != digest:
                raise ValueError("checksum mismatch")
            return _decode(json.loads(text))
        except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
            _warn(f"cache entry {path.name} is corrupt ({exc}); rebuilding it")
            try:
                path.unlink()
            except OSError:
                pass
    value = build()
    try:
        from ..io import atomic_write_text

        text = json.dumps(_encode(value))
        atomic_write_text(path, hashlib.sha256(text.encode()).hexdigest() + "\n" + text)
    except OSError as exc:
        _warn(f"cannot write the cache entry {path} ({exc.strerror or exc})")
    return value


def _encode(value):
    if isinstance(value, ca.Function):
        return {"__casadi_function__": value.serialize()}
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    return value


def _decode(value):
    if isinstance(value, dict):
        if "__casadi_function__" in value:
            return ca.Function.deserialize(value["__casadi_function__"])
        return {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value
