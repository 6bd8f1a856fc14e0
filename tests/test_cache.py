"""The on-disk cache (eha_design.numeric.cache): compiled functions and stored builds.

Hit or miss is told by the compiler-invocation counter ``cache.COMPILES`` (a hit runs no
compiler), every result is compared with the uncompiled function's."""

import json
import os
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from eha_design.numeric import cache

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(cache.compiler() is None, reason="no C compiler")


def _f(name="cache_probe", k=3.0):
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    return ca.Function(name, [x, p], [ca.vertcat(ca.sin(x[0]) * p[0], x[1] * x[2] + k * p[1], ca.exp(x[2]))],
                       ["x", "p"], ["y"])


X, P = np.array([0.1, -0.2, 0.3]), np.array([1.5, 0.25])


def _same(fn, f):
    return np.array_equal(np.asarray(fn(X, P)), np.asarray(f(X, P)))


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv(cache.ENV_DIR, str(d))
    monkeypatch.delenv(cache.ENV_OFF, raising=False)
    return d


def _entries(d: Path) -> list[Path]:
    return sorted((d / "jit").iterdir()) if (d / "jit").is_dir() else []


def test_a_miss_compiles_and_stores_a_hit_runs_no_compiler(cache_dir):
    f = _f()
    n0 = cache.COMPILES[0]
    first = cache.compiled(f)
    assert cache.COMPILES[0] == n0 + 1
    [entry] = _entries(cache_dir)
    assert sorted(p.name for p in entry.iterdir()) == ["lib.so", "meta.json"]
    assert list((cache_dir / "tmp").iterdir()) == []  # the build folder went away
    mtime = (entry / "lib.so").stat().st_mtime_ns
    second = cache.compiled(f)
    assert cache.COMPILES[0] == n0 + 1
    assert (entry / "lib.so").stat().st_mtime_ns == mtime
    assert _same(first, f) and _same(second, f)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "meta", "other_library"])
def test_a_corrupt_entry_is_detected_removed_and_rebuilt(cache_dir, damage, capsys):
    f = _f()
    cache.compiled(f)
    [entry] = _entries(cache_dir)
    lib, meta = entry / "lib.so", entry / "meta.json"
    if damage == "truncate":
        lib.write_bytes(lib.read_bytes()[:1000])
    elif damage == "garbage":
        lib.write_bytes(os.urandom(lib.stat().st_size))
    elif damage == "meta":
        meta.write_text("{not json")
    else:  # another function's library with a matching checksum: only the spot check sees it
        cache.compiled(_f("cache_probe", k=4.0))
        other = next(e for e in _entries(cache_dir) if e != entry)
        lib.write_bytes((other / "lib.so").read_bytes())
        m = json.loads(meta.read_text())
        m["sha256"] = json.loads((other / "meta.json").read_text())["sha256"]
        meta.write_text(json.dumps(m))
    n0 = cache.COMPILES[0]
    fn = cache.compiled(f)
    assert cache.COMPILES[0] == n0 + 1
    assert "corrupt or stale" in capsys.readouterr().err
    assert _same(fn, f)
    n1 = cache.COMPILES[0]
    assert _same(cache.compiled(f), f) and cache.COMPILES[0] == n1  # the rebuilt entry is good


def test_other_flags_or_other_code_are_other_entries(cache_dir):
    f = _f()
    cache.compiled(f, ("-O1",))
    cache.compiled(f, ("-O2",))
    cache.compiled(_f(k=5.0), ("-O1",))
    entries = _entries(cache_dir)
    assert len(entries) == 3
    assert sorted(json.loads((e / "meta.json").read_text())["flags"] for e in entries) == [["-O1"], ["-O1"], ["-O2"]]


def _step():
    """A small accumulating step ``(z, u) -> z_next`` with a second output, as the loop step."""
    z, u = ca.SX.sym("z", 2), ca.SX.sym("u")
    z_next = ca.vertcat(z[0] + 1e-2 * z[1], z[1] - 1e-2 * (ca.sin(z[0]) + 0.1 * z[1]) + 1e-2 * u)
    return ca.Function("cache_step", [z, u], [z_next, z[0] ** 2], ["z", "u"], ["z_next", "e"])


@pytest.mark.parametrize("use_cache", [True, False])
def test_a_chunk_and_its_step_share_one_library_and_equal_the_uncompiled_loop(cache_dir, monkeypatch, use_cache):
    if not use_cache:
        monkeypatch.setenv(cache.ENV_OFF, "1")
    step = _step()
    n0 = cache.COMPILES[0]
    lib_step, lib_chunk = cache.compiled_chunk(step, 7)
    assert cache.COMPILES[0] == n0 + 1  # one compile for both
    assert lib_chunk.name() == "cache_step_chunk"
    z0, U = np.array([0.3, -0.1]), np.linspace(-1.0, 1.0, 7)[None, :]
    want = step.mapaccum("want", 7)(z0, U)
    got = lib_chunk(z0, U)
    for a, b in zip(got, want):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert np.array_equal(np.asarray(lib_step(z0, 0.5)[0]), np.asarray(step(z0, 0.5)[0]))
    if use_cache:
        [entry] = _entries(cache_dir)
        assert json.loads((entry / "meta.json").read_text())["companions"] == ["cache_step_chunk"]
        again = cache.compiled_chunk(step, 7)
        assert cache.COMPILES[0] == n0 + 1  # a hit, the chunk included
        assert np.array_equal(np.asarray(again[1](z0, U)[0]), np.asarray(want[0]))
        cache.compiled_chunk(step, 8)  # another length is another library
        assert len(_entries(cache_dir)) == 2
    else:
        assert not cache_dir.exists()


def test_derivatives_through_a_cached_library_are_the_functions(cache_dir):
    f = _f()
    lib = cache.compiled(f, derivatives=True)
    z, p = ca.MX.sym("z", 3), ca.MX.sym("p", 2)

    def grads(fn):
        acc = fn.mapaccum("acc", 4)
        obj = ca.sumsqr(acc(z, p))
        return ca.Function("g", [z, p], [ca.gradient(obj, z), ca.jacobian(acc(z, p), p)])(X, P)

    for a, b in zip(grads(lib), grads(f)):
        assert np.array_equal(np.asarray(ca.densify(a)), np.asarray(ca.densify(b)))
    assert lib.sparsity_jac(0, 0) == f.sparsity_jac(0, 0)


def test_without_the_cache_a_private_folder_is_used_and_removed(tmp_path, monkeypatch):
    import tempfile

    d, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv(cache.ENV_DIR, str(d))
    monkeypatch.setenv(cache.ENV_OFF, "1")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    f = _f()
    n0 = cache.COMPILES[0]
    assert _same(cache.compiled(f), f) and _same(cache.compiled(f), f)
    assert cache.COMPILES[0] == n0 + 2
    assert not d.exists() and list(tmp.iterdir()) == []


def test_an_unusable_cache_folder_warns_once_and_runs_without(tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(cache.ENV_DIR, str(blocker / "cache"))
    monkeypatch.delenv(cache.ENV_OFF, raising=False)
    f = _f()
    assert _same(cache.compiled(f), f)
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "running without the cache" in err, err


def test_no_cache_on_the_command_line_leaves_nothing(tmp_path):
    work, tmp, d = tmp_path / "work", tmp_path / "tmp", tmp_path / "cache"
    work.mkdir()
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), cache.ENV_DIR: str(d), "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", "pid",
                        "--duration", "0.02", "--no-cache", "--out", "o"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "virtual machine" not in r.stderr  # it did compile
    assert sorted(p.name for p in work.iterdir()) == ["o"]
    assert list(tmp.iterdir()) == [] and not d.exists()


def test_a_stored_build_comes_back_equal_and_a_corrupt_one_is_rebuilt(cache_dir, capsys):
    calls = []

    def build():
        calls.append(1)
        return {"f": _f(), "names": ["a", "b"], "n": 3}

    first = cache.stored("probe", ["key"], build)
    second = cache.stored("probe", ["key"], build)
    assert len(calls) == 1 and second["names"] == ["a", "b"] and second["n"] == 3
    assert second["f"] is not first["f"] and _same(second["f"], first["f"])
    cache.stored("probe", ["other key"], build)
    assert len(calls) == 2
    for p in (cache_dir / "stored").iterdir():
        p.write_text(p.read_text()[:-40] + "garbage")
    third = cache.stored("probe", ["key"], build)
    assert len(calls) == 3 and "corrupt" in capsys.readouterr().err and _same(third["f"], first["f"])


def test_the_stored_vdc_controller_runs_case_1_bit_identical_to_a_fresh_build(cache_dir, monkeypatch):
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.controllers.gains import build_options
    from eha_design.numeric import vdc_step, vdc_stored
    from eha_design.plant.params import builtin_plant
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    plant = builtin_plant()
    gains = shipped_gains("vdc", plant)
    opts = build_options(gains)
    vdc_stored.vdc_functions.cache_clear()
    vdc_step.build_vdc_step.cache_clear()
    fresh = get_controller("vdc", sensors="typical", **opts)  # a miss: derived, then stored
    assert len(list((cache_dir / "stored").glob("vdc-*.json"))) == 1

    builds = []
    real = vdc_step.build_vdc_step
    monkeypatch.setattr(vdc_step, "build_vdc_step", lambda *a: builds.append(a) or real(*a))
    vdc_stored.vdc_functions.cache_clear()
    stored = get_controller("vdc", sensors="typical", **opts)  # a hit: nothing derived
    assert builds == []
    assert stored.step is not fresh.step
    assert (stored.gain_names, stored.state_names, stored.log_names) == (fresh.gain_names, fresh.state_names,
                                                                          fresh.log_names)
    case = get_case(1)
    # in CasADi's VM: the functions themselves are compared, not a compiled library they share
    a = simulate_closed_loop(fresh, plant, case, gains, jit=False)
    b = simulate_closed_loop(stored, plant, case, gains, jit=False)
    assert a.status == b.status == "ok"
    for name in ("x", "u", "readings", "c0"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.extra.keys() == b.extra.keys()
    assert all(np.array_equal(a.extra[k], b.extra[k]) for k in a.extra)
