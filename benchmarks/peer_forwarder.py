"""Benchmark: what the MAVSDK backend's peer-locked forwarder costs (latency and CPU).

The MAVSDK backend reaches every UDP link through :class:`controller.links.forwarder.PeerForwarder`
(the link-trust rule in front of MAVSDK). This compares it with MAVSDK on the vehicle's port
directly (``udpout://``, no peer rule), on one in-process mock vehicle streaming position at
``--rate`` Hz:

- **param round trip**: ``get_param("WPNAV_SPEED")`` timed ``--params`` times (PARAM_REQUEST_READ
  out through the forwarder, PARAM_VALUE back), p50 and p95 in ms;
- **CPU**: process CPU seconds per wall second over ``--seconds`` of streaming (the mock runs in
  this process too, the same in both modes; the difference is the forwarder's), and, with the
  forwarder, its CPU per frame forwarded (the difference divided by the frames).

Prints one JSON line per mode (a tqdm bar on stderr). Run: ``python benchmarks/peer_forwarder.py`` (about 30 s).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from typing import Any

import numpy as np
from tqdm import tqdm

from controller.links import mavsdk_link
from controller.links.base import make_backend
from controller.model.mission import VehicleLink
from sitl_mock.swarm import MockSwarm


async def _measure(mode: str, args: argparse.Namespace, bar: Any) -> dict[str, Any]:
    """One mode's figures; ``bar`` (tqdm) advances per param trip and per second of the CPU window."""
    swarm = MockSwarm(count=1, base_port=None, ekf_warmup_s=0.0).start()
    original = mavsdk_link.MavsdkBackend._peer_locked
    if mode == "direct":
        async def direct(self: Any, url: str, sysids: Any) -> str:
            return mavsdk_link.mavsdk_url(url)

        setattr(mavsdk_link.MavsdkBackend, "_peer_locked", direct)  # noqa: B010 - the direct mode
    try:
        b = make_backend("mavsdk", swarm.origin, ack_timeout_s=0.5, retries=3)
        await b.connect([VehicleLink(f"udpout:127.0.0.1:{swarm.ports[0]}", 1)])
        await b.wait_heartbeat(1, 20.0)
        await b.request_telemetry(1, args.rate)
        while b.position(1) is None:
            await asyncio.sleep(0.02)
        trips = []
        for _ in range(args.params):
            t0 = time.perf_counter()
            await b.get_param(1, "WPNAV_SPEED", 1)
            trips.append((time.perf_counter() - t0) * 1e3)
            bar.update(1)
        frames0 = sum(f.to_mavsdk + f.to_vehicle for f in getattr(b, "forwarders", []))
        cpu0, wall0 = time.process_time(), time.monotonic()
        # the window in whole seconds of sleep (the bar's few updates cost both modes alike)
        for _ in range(math.ceil(args.seconds)):
            await asyncio.sleep(args.seconds / math.ceil(args.seconds))
            bar.update(1)
        cpu_per_s = (time.process_time() - cpu0) / (time.monotonic() - wall0)
        frames = sum(f.to_mavsdk + f.to_vehicle for f in getattr(b, "forwarders", [])) - frames0
        await b.close()
    finally:
        setattr(mavsdk_link.MavsdkBackend, "_peer_locked", original)  # noqa: B010
        swarm.stop()
    return {"mode": mode, "param_p50_ms": round(float(np.percentile(trips, 50)), 3),
            "param_p95_ms": round(float(np.percentile(trips, 95)), 3),
            "cpu_s_per_s": round(cpu_per_s, 4), "frames_forwarded_per_s": round(frames / args.seconds, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=50.0, help="position stream, Hz (default 50)")
    parser.add_argument("--params", type=int, default=200, help="param round trips timed (default 200)")
    parser.add_argument("--seconds", type=float, default=8.0, help="CPU window, wall s (default 8)")
    args = parser.parse_args()
    modes = ("direct", "forwarder")
    with tqdm(total=len(modes) * (args.params + math.ceil(args.seconds)), desc="peer_forwarder", unit="step",
              file=sys.stderr, dynamic_ncols=True) as bar:
        rows = [asyncio.run(_measure(mode, args, bar)) for mode in modes]
    direct, fwd = rows
    if fwd["frames_forwarded_per_s"] > 0:
        fwd["forwarder_cpu_us_per_frame"] = round(
            1e6 * (fwd["cpu_s_per_s"] - direct["cpu_s_per_s"]) / fwd["frames_forwarded_per_s"], 1)
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
