"""``--world``: embedded mock only, a bad world file is one line and exit 2, for run and mock alike."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.timeout(120)


def _skyrelay(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "controller", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=100)


@pytest.mark.parametrize(("args", "text"), [
    (["run", "missions/sitl.toml", "--world", "{ok}"], "--world"),
    (["run", "missions/paper.toml", "--world", "{bad}"], "channel.alpha = 2.1"),
    (["run", "missions/paper.toml", "--world", "{missing}"], "--world"),
    (["mock", "--world", "{ok}"], "--world"),
    (["mock", "--mission", "missions/paper.toml", "--world", "{bad}"], "channel.alpha"),
    (["run", "missions/paper.toml", "--world", "{deep}"], "TOML nesting"),
])
def test_world_errors_are_one_line_and_exit_2(tmp_path: Path, args: list[str], text: str) -> None:
    ok, bad = tmp_path / "ok.toml", tmp_path / "bad.toml"
    ok.write_text("[channel]\nalpha_a2g = 2.1\n")
    bad.write_text("[channel]\nalpha = 2.1\n")
    deep = tmp_path / "deep.toml"
    deep.write_text("[channel]\nx = " + "[" * 5000 + "]" * 5000 + "\n")
    files = {"ok": str(ok), "bad": str(bad), "missing": str(tmp_path / "none.toml"), "deep": str(deep)}
    p = _skyrelay(*(a.format(**files) for a in args))
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0] and "Traceback" not in p.stderr
