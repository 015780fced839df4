"""``skyrelay figures`` shows its progress: a tqdm bar of the planner runs on stderr, off with --no-progress.

The sweep's runner draws the bar (one tick per finished run, stdout left to the files written);
the command asks for it unless told ``--no-progress``. The runs themselves are stand-ins here
(the real sweep is tests/integration/test_figures.py's), run in this process.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import controller.figures
from controller.__main__ import main
from controller.figures import BuildReport
from controller.figures.sweep import RunOutcome, RunSpec, run_specs
from controller.model.mission import load_mission

PAPER = Path(__file__).resolve().parents[2] / "missions" / "paper.toml"


def _outcome(spec: RunSpec) -> RunOutcome:
    return RunOutcome(labels=spec.labels, seed=spec.seed, flow_bps=np.array([1.0]), final_flow_bps=1.0,
                      iterations=1, total_power_w=0.0, worst_margin_db=0.0, wall_s=0.0)


def _specs(n: int) -> list[RunSpec]:
    mission = load_mission(PAPER)
    return [RunSpec(mission=mission, labels={"k": k}, seed=k) for k in range(n)]


def test_the_runner_draws_a_bar_of_the_runs_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    seen: list[str] = []

    def worker(spec: RunSpec) -> RunOutcome:
        seen.append(capsys.readouterr().err)  # the bar as it stood before this run
        time.sleep(0.15)  # longer than tqdm's least interval between redraws (0.1 s)
        return _outcome(spec)

    outcomes = run_specs(_specs(3), workers=1, desc="fig9", worker=worker)
    assert [o.labels["k"] for o in outcomes] == [0, 1, 2]
    err = capsys.readouterr()
    assert "fig9" in seen[0] and "0/3" in seen[0]
    assert "1/3" in seen[1] and "2/3" in seen[2]
    assert "3/3" in err.err and "100%" in err.err and err.out == ""


def test_no_progress_draws_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    run_specs(_specs(2), workers=1, progress=False, worker=_outcome)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(("extra", "progress"), [([], True), (["--no-progress"], False)])
def test_the_command_asks_for_the_bar_unless_told_not_to(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         extra: list[str], progress: bool) -> None:
    asked: dict[str, Any] = {}

    def build(cfg: Any, out: Path, **kwargs: Any) -> BuildReport:
        asked.update(kwargs)
        return BuildReport(files=(), runs=0, sweep_wall_s=0.0, total_wall_s=0.0)

    monkeypatch.setattr(controller.figures, "build_figures", build)
    assert main(["figures", "--quick", "--out", str(tmp_path / "figs"), *extra]) == 0
    assert asked["progress"] is progress
