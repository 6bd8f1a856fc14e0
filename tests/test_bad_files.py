"""Input files that are not text: a one-line error and exit 2 from every reader (plant,
design, gains), nothing written."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("args, what", [
    (["simulate", "--case", "1", "--controller", "pid", "--plant", "{f}"], "plant file"),
    (["verify", "--design", "{f}"], "design file"),
    (["simulate", "--case", "1", "--controller", "pid", "--gains", "{f}"], "gains file"),
])
def test_binary_input_file_exits_2(tmp_path, args, what):
    f = tmp_path / "bin.toml"
    f.write_bytes(bytes([0x8a, 0xff, 0x00, 0xfe]) * 50)  # not UTF-8
    out = tmp_path / "out"
    cmd = [a.format(f=f) for a in args] + (["--out", str(out)] if args[0] == "simulate" else [])
    r = subprocess.run([sys.executable, "-m", "eha_design", *cmd], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"eha-design: error: {f}: not a text file (the {what} must be UTF-8)"]
    assert not out.exists()
