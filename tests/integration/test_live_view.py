"""The live view: ``--connect URL`` and ``--spawn`` stream to a rerun viewer while ``--rrd`` is still written.

The viewer end is rerun's own server, the real ``rerun`` CLI of the venv run headless on a loopback
port (``rerun --port P --save FILE``: a relay that saves every message it receives), so what arrives
live can be read back with rerun's reader and compared with the ``.rrd`` written beside it:

- ``skyrelay sim --connect URL --rrd FILE``: the relay receives the scene and every iteration, the
  same rows as the file (both sinks at once, rerun's ``set_sinks``);
- ``skyrelay run --connect URL --rrd FILE`` (a short flight on the embedded mock): the same, with the
  measured max flow of every flown iteration;
- ``skyrelay sim --spawn`` and ``skyrelay run --spawn``: no display here, so ``rerun`` on the PATH is a
  stub that records how it was started and runs that same headless relay on the port it was given;
  the data arrive there;
- a viewer that is not there costs the live view only: the run exits 0 and the ``.rrd`` is complete;
- a URL rerun cannot use, or ``--spawn`` with ``--connect``, is one line and exit 2 before any work.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.__main__ import main
from controller.record import viz
from controller.record.rrd_read import RrdContents, read_rrd

ROOT = Path(__file__).resolve().parents[2]
RERUN = Path(sys.executable).parent / "rerun"
ITERATIONS = 4

pytestmark = pytest.mark.timeout(180)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the rerun server exited"
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return
        time.sleep(0.1)
    pytest.fail(f"rerun never listened on port {port}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)  # reap it if it was ours
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.send_signal(signal.SIGINT)  # rerun finishes the file it saves on Ctrl-C
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def rerun_relay(port: int, save: Path) -> Iterator[None]:
    """rerun's own server, headless, on 127.0.0.1:``port``, saving what it receives to ``save``."""
    proc = subprocess.Popen([str(RERUN), "--port", str(port), "--save", str(save)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_listening(port, proc)
        yield
    finally:
        _stop(proc)


def _mission(tmp_path: Path) -> Path:
    path = tmp_path / "mission.toml"
    text = (ROOT / "missions" / "field_enu.toml").read_text()
    path.write_text(text.replace("max_iterations = 40", f"max_iterations = {ITERATIONS}"))
    return path


def _iterations(contents: RrdContents) -> list[int]:
    return list(contents.temporal["/metrics/max_flow_bps"]["iteration"])


def _same_recording(live: RrdContents, saved: RrdContents) -> None:
    assert {"/world/bs", "/world/ue", "/world/geofence", "/metrics/max_flow_bps"} <= set(live.entities)
    assert set(saved.entities) <= set(live.entities)
    assert _iterations(live) == _iterations(saved) and len(_iterations(saved)) >= 2  # iteration 0, then flown ones
    assert (live.temporal["/metrics/max_flow_bps"]["Scalars:scalars"]
            == saved.temporal["/metrics/max_flow_bps"]["Scalars:scalars"])


@pytest.mark.parametrize("path", ["relay", "proxy"])  # rerun's path, and the older one it still accepts
def test_connect_streams_to_rerun_and_the_rrd_is_written_too(tmp_path: Path, path: str) -> None:
    port, live, saved = _free_port(), tmp_path / "live.rrd", tmp_path / "saved.rrd"
    with rerun_relay(port, live):
        assert main(["sim", str(_mission(tmp_path)), "--out", str(tmp_path / "r.json"), "--rrd", str(saved),
                     "--connect", f"rerun+http://127.0.0.1:{port}/{path}"]) == 0
    _same_recording(read_rrd(live), read_rrd(saved))


def test_a_bare_connect_streams_to_the_default_url(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--connect`` without a URL: rerun's default (``rerun+http://127.0.0.1:9876/relay``, where a plain
    ``rerun`` listens), here moved to a free port so the test stays off the fixed one."""
    assert viz.DEFAULT_CONNECT_URL == "rerun+http://127.0.0.1:9876/relay"
    port, live, saved = _free_port(), tmp_path / "live.rrd", tmp_path / "saved.rrd"
    monkeypatch.setattr(viz, "DEFAULT_CONNECT_URL", f"rerun+http://127.0.0.1:{port}/relay")
    with rerun_relay(port, live):
        assert main(["sim", str(_mission(tmp_path)), "--out", str(tmp_path / "r.json"), "--rrd", str(saved),
                     "--connect"]) == 0
    _same_recording(read_rrd(live), read_rrd(saved))


def test_run_streams_the_flight_live_and_writes_the_rrd(tmp_path: Path) -> None:
    """``skyrelay run`` on the embedded mock (a whole, short flight: kept beside its helpers)."""
    port, live, saved = _free_port(), tmp_path / "live.rrd", tmp_path / "saved.rrd"
    mission = _mission(tmp_path)
    mission.write_text(mission.read_text().replace('end_action = "land"', 'end_action = "hold"'))
    with rerun_relay(port, live):
        assert main(["run", str(mission), "--out", str(tmp_path / "r.json"), "--log", str(tmp_path / "f.jsonl"),
                     "--max-iterations", "2", "--rrd", str(saved), "--connect", f"rerun+http://127.0.0.1:{port}/relay"]
                    ) == 0
    live_contents, saved_contents = read_rrd(live), read_rrd(saved)
    _same_recording(live_contents, saved_contents)
    measured = "/metrics/max_flow_bps/measured"
    assert live_contents.temporal[measured]["Scalars:scalars"] == saved_contents.temporal[measured]["Scalars:scalars"]
    assert len(saved_contents.temporal[measured]["Scalars:scalars"]) == 2  # the two flown iterations


@pytest.mark.parametrize("command", ["sim", "run"])
def test_spawn_starts_the_viewer_on_the_path_and_streams_to_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              command: str) -> None:
    port, live, argv_file = _free_port(), tmp_path / "live.rrd", tmp_path / "viewer-argv"
    stub_dir = tmp_path / "bin"
    stub_dir.mkdir()
    stub = stub_dir / "rerun"
    # the viewer rerun's spawn starts: record its arguments, then be rerun's headless server on its --port
    stub.write_text(f"""#!{sys.executable}
import os, sys
open({str(argv_file)!r}, "w").write("\\n".join([str(os.getpid()), *sys.argv[1:]]))  # execv keeps the pid
port = next(a.split("=", 1)[1] for a in sys.argv if a.startswith("--port="))
os.execv({str(RERUN)!r}, [{str(RERUN)!r}, "--port", port, "--save", {str(live)!r}])
""")
    stub.chmod(0o755)
    monkeypatch.setenv("PATH", f"{stub_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setattr(viz, "SPAWN_PORT", port)
    saved = tmp_path / "saved.rrd"
    mission = _mission(tmp_path)
    extra: list[str] = []
    if command == "run":  # a short flight on the embedded mock, ending in a hold
        mission.write_text(mission.read_text().replace('end_action = "land"', 'end_action = "hold"'))
        extra = ["--log", str(tmp_path / "f.jsonl"), "--max-iterations", "2"]
    try:
        assert main([command, str(mission), "--out", str(tmp_path / "r.json"), "--rrd", str(saved), *extra,
                     "--spawn"]) == 0
    finally:
        if argv_file.exists():  # the viewer rerun started (detached): this test's own, by its pid
            pid = int(argv_file.read_text().split("\n")[0])
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGINT)
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and _alive(pid):
                time.sleep(0.2)
    args = argv_file.read_text().split("\n")[1:]
    assert f"--port={port}" in args and "--expect-data-soon" in args
    _same_recording(read_rrd(live), read_rrd(saved))


def test_a_viewer_that_is_not_there_costs_only_the_live_view(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    saved = tmp_path / "saved.rrd"
    assert main(["sim", str(_mission(tmp_path)), "--out", str(tmp_path / "r.json"), "--rrd", str(saved),
                 "--connect", f"rerun+http://127.0.0.1:{_free_port()}/relay"]) == 0
    assert "rerun viewer:" in capsys.readouterr().err
    assert _iterations(read_rrd(saved))[:2] == [0, 1]


@pytest.mark.parametrize(("extra", "expected"), [
    (["--connect", "http://127.0.0.1:9876/relay"], "--connect = 'http://127.0.0.1:9876/relay': expected a rerun URL"),
    (["--spawn", "--connect"], "expected either --spawn (a new viewer) or --connect (a running one)"),
])
def test_bad_live_view_options_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                            expected: str) -> None:
    out = tmp_path / "r.json"
    assert main(["sim", str(_mission(tmp_path)), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1 and not out.exists()

