"""How the Fig. 3 knee I_max moves with the SI area, the initial placement and the number of relays.

Run ``python benchmarks/fig3_knee.py`` (not part of the tests; ``--workers K`` local processes).
It writes ``docs/figures/fig3_knee_sensitivity.csv`` and prints one JSON line per variant;
``docs/RESULTS.md`` (Fig. 3) quotes it.

Every variant is the Fig. 3 3D sweep of ``skyrelay figures`` with the reading that matches the
paper (eta not applied, ``radio.reference_loss = "none"``): caps -50 to -10 dBm in 4 dB steps,
SI layout seeds 1-3, planner to its stopping rule or 200 iterations
(:func:`controller.figures.sweep.make_variant`, :func:`controller.figures.sweep.run_specs`), and
the knee of the seed-mean curve by :func:`controller.figures.common.knee_dbm` (1% and 5% criteria).
One factor changes at a time from the paper mission (SI box x in [0, 200] m, y in +-100 m; 8
relays evenly spaced on the BS-UE segment):

- ``si_half_width_m``: the SI box's y range +-50, +-100, +-200, +-300 m (7 SIs, x range kept);
- ``placement``: ``segment`` (the paper mission), ``raised`` (the same points 40 m higher), ``spread``
  (the segment points moved to y = +-30 m alternately);
- ``n_uav``: 4, 8, 16 relays evenly spaced on the segment;
- ``combined``: the widest SI box (+-300 m) with the raised start, the two changes that lowered it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.figures.common import knee_dbm, write_csv  # noqa: E402
from controller.figures.sweep import RunSpec, SiLayout, chain_initial_m, make_variant, read_layout, run_specs  # noqa: E402
from controller.model.mission import Mission, load_mission  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CAPS_DBM = tuple(float(x) for x in range(-50, -9, 4))
SEEDS = (1, 2, 3)


def variants(base: Mission, layout: SiLayout) -> list[tuple[dict[str, Any], Mission, SiLayout]]:
    """``(labels, mission, layout)`` of every variant (one factor at a time; module docstring)."""
    out: list[tuple[dict[str, Any], Mission, SiLayout]] = []
    seg = base.uav_initial_m
    for half in (50.0, 100.0, 200.0, 300.0):
        lay = dataclasses.replace(layout, y_range_m=(-half, half))
        out.append(({"factor": "si_half_width_m", "si_half_width_m": half, "placement": "segment", "n_uav": 8},
                     base, lay))
    raised = seg + np.array([0.0, 0.0, 40.0])
    spread = seg + np.column_stack([np.zeros(len(seg)), 30.0 * (-1.0) ** np.arange(len(seg)), np.zeros(len(seg))])
    for name, pts in (("raised", raised), ("spread", spread)):
        out.append(({"factor": "placement", "si_half_width_m": 100.0, "placement": name, "n_uav": 8},
                    base.replace(uav_initial_m=pts), layout))
    for n in (4, 16):
        pts = chain_initial_m(base.bs_m, base.ue_m, n, base.safety.altitude_min_m)
        out.append(({"factor": "n_uav", "si_half_width_m": 100.0, "placement": "segment", "n_uav": n},
                    base.replace(uav_initial_m=pts, uav_sysids=tuple(range(1, n + 1))), layout))
    # the two changes that lowered the knee, together
    wide = dataclasses.replace(layout, y_range_m=(-300.0, 300.0))
    out.append(({"factor": "combined", "si_half_width_m": 300.0, "placement": "raised", "n_uav": 8},
                base.replace(uav_initial_m=raised), wide))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=None, help="local processes (default: one per core)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures", help="output directory")
    args = ap.parse_args(argv)
    path = ROOT / "missions" / "paper.toml"
    base, layout = load_mission(path), read_layout(path)
    t0 = time.perf_counter()
    rows = []
    cases = variants(base, layout)
    for k, (labels, mission, lay) in enumerate(cases, start=1):
        specs = [RunSpec(make_variant(mission, lay, seed=s, mode="3d", reference_loss="none", i_th_dbm=th),
                         labels={**labels, "i_th_dbm": th}, seed=s)
                 for th in CAPS_DBM for s in SEEDS]
        # one tqdm bar per variant on stderr (stdout keeps the JSON lines)
        outcomes = run_specs(specs, workers=args.workers, progress=True,
                             desc=f"fig3_knee {k}/{len(cases)} {labels['factor']}")
        mean = [float(np.mean([o.final_flow_bps for o in outcomes if o.labels["i_th_dbm"] == th])) for th in CAPS_DBM]
        row = {**labels, "knee_i_max_dbm": knee_dbm(CAPS_DBM, mean),
               "knee_i_max_dbm_5pct": knee_dbm(CAPS_DBM, mean, 0.05),
               "plateau_bps": mean[-1], "floor_bps": mean[0],
               "flow_at_-22_dbm_bps": mean[CAPS_DBM.index(-22.0)],
               "capped_runs": sum(o.iterations >= mission.planner.max_iterations for o in outcomes)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = list(rows[0])
    write_csv(args.out / "fig3_knee_sensitivity.csv", keys, [[r[k] for k in keys] for r in rows])
    print(json.dumps({"wall_s": round(time.perf_counter() - t0, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
