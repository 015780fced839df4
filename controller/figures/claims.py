"""The paper's claims beside our measured numbers, computed from the CSVs the figures wrote.

One job: read ``fig2_convergence.csv``, ``fig3_threshold.csv``, ``fig3_knee.csv``,
``fig4_peak.csv`` and ``ablation_summary.csv`` from the output directory and write
``claims.csv`` (``claim, reading, item, paper, measured, unit, source``): every number that
``docs/RESULTS.md`` quotes, so the document never carries a number no command produced.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from controller.figures.common import MODES, write_csv

NAME = "claims"
#: The paper's knee I_max per mode (Sec. V, Fig. 3), dBm.
PAPER_KNEE_DBM = {"3d": -22.0, "yz": -22.0, "xy": -18.0, "xz": -18.0}
PAPER_PEAK_ALTITUDE_M = 200.0


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _f(x: str) -> float:
    return float(x)


def _ratio(a: float, b: float) -> float:
    """``a / b``, NaN when ``b`` is 0 (a mode whose flow fell to zero has no ratio)."""
    return a / b if b > 0 else math.nan


def claim_rows(out_dir: Path) -> list[list[Any]]:
    """Every claim row; see the module docstring for the columns."""
    rows: list[list[Any]] = []
    fig2 = _read(out_dir / "fig2_convergence.csv")
    fig3 = _read(out_dir / "fig3_threshold.csv")
    readings = list(dict.fromkeys(r["reading"] for r in fig3))

    for reading in readings:
        # Fig. 2: final (last iteration) seed-mean flow per mode
        last: dict[str, float] = {}
        for mode in MODES:
            its = [r for r in fig2 if r["reading"] == reading and r["mode"] == mode]
            last[mode] = _f(max(its, key=lambda r: int(r["iteration"]))["mean_bps"])
        for mode in MODES[1:]:
            rows.append(["3D over 2D, converged flow (Fig. 2)", reading, f"3d / {mode}", "about 2 (up to)",
                         _ratio(last["3d"], last[mode]), "ratio", "fig2_convergence.csv"])
        # Fig. 3: per cap, 3D against the best 2D mode
        caps = sorted({_f(r["i_th_dbm"]) for r in fig3 if r["reading"] == reading})
        mean = {(r["mode"], _f(r["i_th_dbm"])): _f(r["mean_bps"]) for r in fig3 if r["reading"] == reading}
        wins = sum(1 for c in caps if mean[("3d", c)] >= max(mean[(m, c)] for m in MODES[1:]))
        rows.append(["3D beats every 2D mode (Fig. 3)", reading, "caps where 3D >= best 2D",
                     f"{len(caps)} of {len(caps)}", wins, f"of {len(caps)} caps", "fig3_threshold.csv"])
        # ratios only where the 2D flow is not zero (under a tight cap every mode can end at 0)
        best2d = {c: max(mean[(m, c)] for m in MODES[1:]) for c in caps}
        worst2d = {c: min(mean[(m, c)] for m in MODES[1:]) for c in caps}
        ratios_best = [mean[("3d", c)] / best2d[c] for c in caps if best2d[c] > 0] or [math.nan]
        ratios_worst = [mean[("3d", c)] / worst2d[c] for c in caps if worst2d[c] > 0] or [math.nan]
        rows.append(["3D up to about twice 2D (Fig. 3)", reading, "max over caps of 3D / best 2D", "about 2",
                     max(ratios_best), "ratio", "fig3_threshold.csv"])
        rows.append(["3D up to about twice 2D (Fig. 3)", reading, "min over caps of 3D / best 2D", "> 1",
                     min(ratios_best), "ratio", "fig3_threshold.csv"])
        rows.append(["3D up to about twice 2D (Fig. 3)", reading, "max over caps of 3D / worst 2D", "about 2",
                     max(ratios_worst), "ratio", "fig3_threshold.csv"])

    for r in _read(out_dir / "fig3_knee.csv"):
        grid = "" if r["grid"] == "paper" else f", {r['grid']} cap grid"
        rows.append([f"knee I_max (Fig. 3{grid})", r["reading"], r["mode"], PAPER_KNEE_DBM[r["mode"]],
                     _f(r["knee_i_max_dbm"]), "dBm (-inf: flat over the grid)", "fig3_knee.csv"])
        rows.append([f"knee I_max (Fig. 3{grid}), 5% criterion", r["reading"], r["mode"], PAPER_KNEE_DBM[r["mode"]],
                     _f(r["knee_i_max_dbm_5pct"]), "dBm (-inf: flat over the grid)", "fig3_knee.csv"])
    for r in _read(out_dir / "fig4_peak.csv"):
        th = _f(r["i_th_dbm"])
        rows.append(["flow vs UE altitude peaks near 200 m (Fig. 4)", r["reading"],
                     "I_th " + ("none" if math.isinf(th) else f"{th:g} dBm"), PAPER_PEAK_ALTITUDE_M,
                     _f(r["peak_altitude_m"]), "m", "fig4_peak.csv"])

    summ = _read(out_dir / "ablation_summary.csv")
    for reading in readings:
        by = {(r["objective"], r["min_power_stage"]): r for r in summ if r["reading"] == reading}
        on, off, soft = by[("lambda2", "True")], by[("lambda2", "False")], by[("softmin", "True")]
        rows.append(["min-power stage saves total power (beyond the paper)", reading, "total power off - on", "-",
                     _f(off["mean_total_power_dbm"]) - _f(on["mean_total_power_dbm"]), "dB", "ablation_summary.csv"])
        rows.append(["min-power stage widens the interference margin", reading, "worst margin on - off", "-",
                     _f(on["mean_worst_margin_db"]) - _f(off["mean_worst_margin_db"]), "dB", "ablation_summary.csv"])
        rows.append(["min-power stage keeps the flow", reading, "flow on / off", "-",
                     _ratio(_f(on["mean_flow_bps"]), _f(off["mean_flow_bps"])), "ratio", "ablation_summary.csv"])
        rows.append(["softmin objective vs lambda_2 ascent (beyond the paper)", reading, "flow softmin / lambda2", "-",
                     _ratio(_f(soft["mean_flow_bps"]), _f(on["mean_flow_bps"])), "ratio", "ablation_summary.csv"])
    return rows


def write_claims(out_dir: Path) -> Path:
    """Write ``claims.csv`` into ``out_dir`` from the figure CSVs already there."""
    return write_csv(out_dir / "claims.csv", ["claim", "reading", "item", "paper", "measured", "unit", "source"],
                     claim_rows(out_dir))
