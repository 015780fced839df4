"""Fly the paper mission in channels it does not know: estimation off against on, per seeded world.

Each world is a ``sitl_mock.world.World`` the embedded mock flies in and the controller never sees:
three families, ``--worlds`` seeded worlds each,

- ``exponent``: ``alpha_a2a`` and ``alpha_a2g`` each off by a uniform draw in [-0.2, +0.2];
- ``offset``: the reference loss off by a uniform draw in [-6, +6] dB;
- ``shadowing``: log-normal shadowing of sigma in [4, 8] dB, decorrelation in [20, 60] m,

on ``missions/paper.toml`` with ``reference_loss = "none"`` (eta not applied: the caps bind). Per
world the mission flies with ``radio.estimation = "off"`` and ``"on"``, and, for the parametric
families, an informed run (the mission given the world's true exponents and reference loss, no
estimation). One JSON line per world on stdout: the mock's worst true excess over a cap airborne,
vehicle-seconds over a cap airborne, the true final flow, and the informed run's true flow; a tqdm
bar of the flights on stderr.

    python benchmarks/radio_mismatch.py --worlds 2 [--families exponent,offset,shadowing] [--speedup 10] [--cap-risk P]
        [--listen-s S] [--max-iterations K] [--modes off,on,informed]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.commands.run import fly  # noqa: E402
from controller.model.mission import Mission, load_mission  # noqa: E402
from sitl_mock.world import ChannelTruth, World  # noqa: E402

FAMILIES = ("exponent", "offset", "shadowing")
#: the flights' progress lines on stderr (--progress)
PROGRESS = False
SPEED_OF_LIGHT_M_S = 299_792_458.0


def base_mission(speedup: float, max_iterations: int, cap_risk: float | None = None,
                 listen_s: float | None = None) -> Mission:
    m = load_mission(ROOT / "missions" / "paper.toml")
    radio = dataclasses.replace(m.radio, reference_loss="none")
    if cap_risk is not None:
        radio = dataclasses.replace(radio, cap_risk=cap_risk)
    if listen_s is not None:
        radio = dataclasses.replace(radio, listen_s=listen_s)
    return m.replace(radio=radio,
                     mock=dataclasses.replace(m.mock, speedup=speedup, ekf_warmup_s=1.0),
                     planner=dataclasses.replace(m.planner, max_iterations=max_iterations))


def draw(family: str, k: int) -> ChannelTruth:
    rng = np.random.default_rng([sum(map(ord, family)), k])
    if family == "exponent":
        return ChannelTruth(alpha_a2a=2.05 + float(rng.uniform(-0.2, 0.2)),
                            alpha_a2g=2.32 + float(rng.uniform(-0.2, 0.2)), seed=k)
    if family == "offset":
        return ChannelTruth(eta_offset_db=float(rng.uniform(-6.0, 6.0)), seed=k)
    return ChannelTruth(shadowing_sigma_db=float(rng.uniform(4.0, 8.0)),
                        shadowing_decorrelation_m=float(rng.uniform(20.0, 60.0)), seed=k)


def informed(mission: Mission, world: World) -> Mission:
    """The mission told the world's exponents and reference loss (eta through the carrier frequency:
    ``eta = 20 log10(4 pi f_c / c)``)."""
    f_c = SPEED_OF_LIGHT_M_S / (4.0 * math.pi) * 10.0 ** (world.eta_db / 20.0)
    return mission.replace(radio=dataclasses.replace(mission.radio, alpha_a2a=world.alpha_a2a,
                                                     alpha_a2g=world.alpha_a2g, reference_loss="free_space",
                                                     carrier_hz=f_c, estimation="off"))


def fly_once(mission: Mission, world: World, label: str, bar: Any) -> dict[str, Any]:
    """One flight's figures; ``bar`` (tqdm) shows ``label`` while it flies and advances after it."""
    t0 = time.monotonic()
    bar.set_postfix_str(label)
    try:
        r = asyncio.run(fly(mission, progress=PROGRESS, world=world))
    except Exception as exc:  # noqa: BLE001 - a failed flight (overload: a timeout) is a line, not the end
        return {"error": f"{type(exc).__name__}: {exc}", "wall_s": round(time.monotonic() - t0, 1)}
    finally:
        bar.update(1)
    caps = r.get("true_caps_in_flight", {})
    return {"worst_excess_airborne_db": caps.get("worst_excess_airborne_db"),
            "vehicle_s_over_cap_airborne": caps.get("vehicle_s_over_cap_airborne"),
            "true_final_flow_bps": r.get("true_max_flow_bps"), "model_final_flow_bps": r.get("max_flow_bps"),
            "reported_final_flow_bps": r.get("reported_max_flow_bps"),
            "controller_caps_hold": (r.get("caps_in_flight") or {}).get("caps_hold"),
            "iterations": r.get("iterations_flown"), "wall_s": round(time.monotonic() - t0, 1),
            "estimate": {k: v for k, v in (r.get("radio_estimate") or {}).items()
                         if k in ("alpha_a2a", "alpha_a2g", "eta_offset_db", "shadowing_sigma_db", "rejected_bins",
                                   "last_fit_s")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=20, help="worlds per family (default 20)")
    ap.add_argument("--first", type=int, default=0, help="index of the first world (default 0)")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--speedup", type=float, default=10.0, help="mock speedup (default 10)")
    ap.add_argument("--max-iterations", type=int, default=60,
                    help="planner.max_iterations (default 60: convergence and the listen after it)")
    ap.add_argument("--progress", action="store_true", help="each flight's progress lines on stderr")
    ap.add_argument("--cap-risk", type=float, default=None, help="radio.cap_risk (default: the mission's)")
    ap.add_argument("--listen-s", type=float, default=None, help="radio.listen_s (default: the mission's)")
    ap.add_argument("--modes", default="off,on,informed",
                    help="which flights per world (default off,on,informed; informed only for the parametric families)")
    args = ap.parse_args()
    modes = args.modes.split(",")
    if not modes or not set(modes) <= {"off", "on", "informed"}:
        ap.error(f"--modes {args.modes!r}: expected a comma-separated subset of off,on,informed")
    global PROGRESS
    PROGRESS = args.progress
    base = base_mission(args.speedup, args.max_iterations, args.cap_risk, args.listen_s)
    families = args.families.split(",")
    flights = sum(args.worlds * len([m for m in modes if m != "informed" or family != "shadowing"])
                  for family in families)
    bar = tqdm(total=flights, desc="radio_mismatch", unit="flight", file=sys.stderr, dynamic_ncols=True)
    for family in families:
        for k in range(args.first, args.first + args.worlds):
            truth = draw(family, k)
            line: dict[str, Any] = {"family": family, "world": k, "truth": dataclasses.asdict(truth)}
            for mode in [m for m in ("off", "on") if m in modes]:
                m = base.replace(radio=dataclasses.replace(base.radio, estimation=mode))
                line[mode] = fly_once(m, World(m, truth), f"{family} {k} estimation {mode}", bar)
            if family != "shadowing" and "informed" in modes:
                world = World(base, truth)
                mi = informed(base, world)
                line["informed"] = fly_once(mi, World(mi, ChannelTruth(seed=k)), f"{family} {k} informed", bar)
                flow = line["informed"].get("true_final_flow_bps")
                if flow and "on" in line and line["on"].get("true_final_flow_bps") is not None:
                    line["on_over_informed"] = line["on"]["true_final_flow_bps"] / flow
            print(json.dumps(line), flush=True)
    bar.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
