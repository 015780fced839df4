"""How wide the chance constraint's margin is at a place a relay has measured, by reports heard there.

A cap built on a learned UAV-SI gain keeps ``z(1 - cap_risk)`` standard deviations of the gain's
posterior (``controller.model.channel_estimate``). Where the relay hovers, that deviation is the
reports' own: a report is the true gain plus ``noise_db`` (1 dB) of noise, quantized to 1 dB, so
``n`` of them pin the gain to ``sqrt((noise_db^2 + 1/12) / n)`` at best. This prints, for ``n``
reports at one place (after a 100 m approach path of 2 reports per 5 m), the posterior deviation
the estimator gives, that measurement limit, the margin at each ``--cap-risk``, and what a hold
adds on top (``path_upper_db`` of the place with a ``--hold-margin-m`` tracking margin, over the
place's own bound): the flow a parametric world loses against an informed run (which keeps no
margin) is this margin's.

    python benchmarks/radio_margin.py [--cap-risk 0.001,0.01] [--hold-margin-m 1.5] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.model.channel_estimate import ChannelEstimate, EstimateConfig  # noqa: E402
from controller.model.mission import load_mission  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cap-risk", default="0.001,0.01", help="comma-separated per-cap risks")
    ap.add_argument("--hold-margin-m", type=float, default=1.5, help="tracking margin of a hold, m")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    m = load_mission(ROOT / "missions" / "paper.toml")
    si, eta, alpha = m.interference.si_m, m.radio.eta_db, m.radio.alpha_a2g
    place = np.array([100.0, 0.0, 30.0])  # mission ENU m

    def gain_db(q: np.ndarray) -> np.ndarray:
        return -(eta + 10.0 * alpha * np.log10(np.linalg.norm(q - si, axis=1)))

    for n in (2, 5, 10, 20, 40, 80, 160):
        rng = np.random.default_rng([args.seed, n])
        est = ChannelEstimate(m, EstimateConfig())
        for x in np.arange(0.0, 100.0, 5.0):  # the approach: 2 reports per SI every 5 m
            q = np.array([x, 0.0, 30.0])
            for _ in range(2):
                for j, g in enumerate(gain_db(q)):
                    est.add_si(j, 1, q, float(np.round(g + rng.normal(0.0, 1.0))))
        for _ in range(n):
            for j, g in enumerate(gain_db(place)):
                est.add_si(j, 1, place, float(np.round(g + rng.normal(0.0, 1.0))))
        est.fit()
        sd = float(est.si_residual(place[None])[1].max())
        row = {"reports_at_place": n, "posterior_sd_db": round(sd, 3),
               "measurement_limit_db": round(math.sqrt((1.0 + 1.0 / 12.0) / n), 3)}
        for risk in (float(r) for r in args.cap_risk.split(",")):
            row[f"margin_db_at_risk_{risk:g}"] = round(EstimateConfig(cap_risk=risk).z * sd, 2)
        hold = est.path_upper_db(place[None], args.hold_margin_m) - est.si_upper_db(place[None]).max(axis=0)
        row["hold_widening_db"] = round(float(hold.max()), 2)
        print(json.dumps(row))


if __name__ == "__main__":
    main()
