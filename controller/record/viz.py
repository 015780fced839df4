"""Visual logging of a relay mission to rerun: the 3D scene and the metrics, per planner iteration.

One :class:`RerunLogger` writes one rerun recording (its own :class:`rerun.RecordingStream`, never
the SDK's global one, so tests and sweeps can hold several at once), with the layout of
:mod:`controller.record.blueprint` as its default blueprint. Entities (positions mission ENU m):

- ``world/bs``, ``world/ue``, ``world/si/<k>`` (each SI with its cap, received interference and
  margin), ``world/geofence``, ``world/uav/<sysid>`` (position, power label, trajectory so far),
  ``world/links`` (one segment per hop coloured by rate, the bottleneck thicker);
- ``metrics/max_flow_bps`` (and ``/measured`` in a flight), ``metrics/lambda2``,
  ``power/<sysid>_dbm``, ``power/cap_dbm``, ``interference/<k>_dbm`` with the cap as Scalars;
- timelines ``iteration`` and ``time`` (mission time when given, else wall seconds since opened).

An SI's interference is the largest ``P_i |h_im|^2`` over the UAVs: under TDMA one relay transmits
at a time, so the worst slot is what the co-existing receiver sees and ``eqn:joint_opt_4`` bounds.

Logging must not slow the control loop: :meth:`RerunLogger.log_iteration` only buffers, and the
buffer goes out as columns (``send_columns``) every ``flush_interval_s`` and on close
(``benchmarks/viz_overhead.py`` measures it). The command-line shape mirrors rerun's
``script_add_args`` / ``script_setup`` / ``script_teardown`` (:func:`add_arguments`,
:func:`logger_from_args`, :meth:`RerunLogger.close`) without the global recording: ``--spawn``
opens a viewer, ``--connect [URL]`` streams to one, ``--rrd FILE`` writes the file (beside
either, through rerun's ``set_sinks``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from controller.core.errors import InputError
from controller.core.units import format_rate, w_to_dbm
from controller.model.mission import Mission
from controller.record.blueprint import REFERENCE_RGB as _REFERENCE_RGB
from controller.record.blueprint import mission_blueprint
from controller.record.rerun_columns import column, descriptor, strip_column, trail_column

__all__ = [
    "IterationLike",
    "RerunLogger",
    "add_arguments",
    "hop_colors",
    "logger_from_args",
]

APPLICATION_ID = "skyrelay"
#: Where ``--connect`` streams without a URL: a viewer started with plain ``rerun`` (rerun's default).
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/relay"
#: The port ``--spawn`` starts the viewer on (rerun's default, so a viewer already open is reused).
SPAWN_PORT = 9876

# Colour stops (RGB) from a slow hop (red) through amber to a fast hop (green).
_RATE_STOPS = np.array([[215, 48, 39], [252, 174, 97], [254, 224, 139], [166, 217, 106], [26, 152, 80]], float)
_BOTTLENECK_RGB = (230, 0, 230)
_BS_RGB, _UE_RGB, _SI_RGB, _UAV_RGB = (40, 90, 230), (20, 170, 60), (220, 40, 40), (250, 170, 20)
#: the measured max flow beside the plan's (which keeps rerun's default colour)
_MEASURED_RGB = (120, 120, 120)

class IterationLike(Protocol):
    """What the logger reads from a planner iteration (``controller.optim.iteration.IterationResult``).

    Read-only properties, so a frozen dataclass (or any object with these attributes) satisfies it.
    """

    @property
    def iteration(self) -> int: ...
    @property
    def uav_positions_m(self) -> NDArray[np.float64]: ...
    @property
    def uav_power_dbm(self) -> NDArray[np.float64]: ...
    @property
    def max_flow_bps(self) -> float: ...
    @property
    def lambda2(self) -> float: ...
    @property
    def hop_rates_bps(self) -> NDArray[np.float64]: ...
    @property
    def interference_w(self) -> NDArray[np.float64]: ...


def hop_colors(hop_rates_bps: NDArray[np.float64]) -> NDArray[np.uint8]:
    """RGB colour per hop: the slowest hop of the iteration red, the fastest green.

    Parameters
    ----------
    hop_rates_bps:
        ``(H,)`` hop rates in bit/s, or ``(T, H)`` for T iterations at once.

    Returns
    -------
    ``(H, 3)`` (or ``(T, H, 3)``) uint8 colours; each iteration's bottleneck hop (its minimum)
    gets the bottleneck magenta.
    """
    rates = np.asarray(hop_rates_bps, dtype=float)
    r2 = np.atleast_2d(rates)
    lo = r2.min(axis=1, keepdims=True)
    span = r2.max(axis=1, keepdims=True) - lo
    frac = np.divide(r2 - lo, span, out=np.zeros_like(r2), where=span > 0)
    pos = frac * (len(_RATE_STOPS) - 1)
    k = np.minimum(pos.astype(int), len(_RATE_STOPS) - 2)
    w = (pos - k)[..., None]
    rgb = (1.0 - w) * _RATE_STOPS[k] + w * _RATE_STOPS[k + 1]
    rgb[np.arange(r2.shape[0]), np.argmin(r2, axis=1)] = _BOTTLENECK_RGB
    out = np.round(rgb).astype(np.uint8)
    return out[0] if rates.ndim == 1 else out


@dataclass
class _Row:
    """One logged iteration, as the arrays the flush turns into columns."""

    iteration: int
    time_s: float
    sysids: tuple[int, ...]
    positions_m: NDArray[np.float64]          # (n, 3) where the UAVs are (targets, or measured)
    targets_m: NDArray[np.float64] | None     # (n, 3) planner targets when positions are measured
    power_dbm: NDArray[np.float64]            # (n,)
    max_flow_bps: float
    measured_max_flow_bps: float              # NaN unless a flown iteration gave one
    lambda2: float
    hop_rates_bps: NDArray[np.float64]        # (n + 1,)
    si_interference_dbm: NDArray[np.float64]  # (M,)
    trail_len: dict[int, int]                 # sysid -> length of its trajectory so far


class RerunLogger:
    """Log a mission and its planner iterations to one rerun recording.

    Parameters
    ----------
    mission:
        The mission being planned or flown (node positions in mission ENU metres).
    rrd_path:
        Save the recording to this ``.rrd`` file.
    spawn:
        Open a rerun viewer and stream to it.
    connect:
        Stream to the rerun viewer or relay already listening at this URL (``rerun+http://HOST:PORT/relay``);
        ``""`` for rerun's default, :data:`DEFAULT_CONNECT_URL`. Alongside ``rrd_path`` both sinks get
        every message (``set_sinks``); a viewer that cannot be reached costs the live view only.
    recording_id:
        rerun recording id; a fresh UUID by default so two loggers never merge.
    flush_interval_s:
        Send buffered iterations when this much wall time has passed since the last send.
    memory:
        Keep the recording in memory only (no file, no viewer): what the overhead benchmark uses
        to isolate the logging cost from disk speed.

    Notes
    -----
    With neither ``rrd_path``, ``spawn`` nor ``memory`` the data stay in rerun's buffered sink;
    use the logger as a context manager or call :meth:`close` so files are complete.
    """

    def __init__(
        self,
        mission: Mission,
        *,
        rrd_path: str | Path | None = None,
        spawn: bool = False,
        connect: str | None = None,
        recording_id: str | None = None,
        flush_interval_s: float = 1.0,
        memory: bool = False,
    ) -> None:
        import rerun as rr  # here: rerun takes about a second to import, and only a logger needs it

        if flush_interval_s < 0 or not math.isfinite(flush_interval_s):
            raise InputError("flush_interval_s", flush_interval_s, "a finite number of seconds >= 0")
        self._rr = rr
        self.mission = mission
        self.flush_interval_s = float(flush_interval_s)
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self.recording = rr.RecordingStream(
            APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()), make_default=False,
            make_thread_default=False,
        )
        self._memory = None
        sinks: list[Any] = []
        if self.rrd_path is not None:
            if self.rrd_path.parent and not self.rrd_path.parent.exists():
                raise InputError("--rrd", str(self.rrd_path), "a file in an existing directory")
            sinks.append(rr.FileSink(str(self.rrd_path)))
        if spawn and connect is not None:
            raise InputError("--connect", connect, "either --spawn (a new viewer) or --connect (a running one)")
        if spawn:
            # start the viewer without connecting, so file and viewer sinks can be set together
            # (rerun reuses a viewer already listening on the port)
            self.recording.spawn(port=SPAWN_PORT, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/relay"))
        self.connect_url = (connect or DEFAULT_CONNECT_URL) if connect is not None else None
        if self.connect_url is not None:
            try:
                sinks.append(rr.GrpcSink(self.connect_url))
            except (RuntimeError, ValueError) as exc:
                raise InputError("--connect", self.connect_url, "a rerun URL rerun+http://HOST:PORT/relay "
                                 f"({str(exc).splitlines()[0]})") from None
        if sinks:
            self.recording.set_sinks(*sinks, default_blueprint=mission_blueprint(mission))
        elif memory:
            # held so the in-memory sink lives as long as the logger (the benchmark measures it)
            self._memory = self.recording.memory_recording()
        self._t0 = time.monotonic()
        self._last_flush = self._t0
        self._rows: list[_Row] = []
        self._trail: dict[int, list[NDArray[np.float64]]] = {}
        self._last_iteration = 0
        self._styled: set[int] = set()
        self._styled_targets: set[int] = set()
        self._measured_series = False
        self._closed = False
        self._sysids = tuple(int(s) for s in mission.uav_sysids)
        self._i_th_dbm = np.asarray(mission.interference.i_th_dbm, dtype=float).reshape(-1)
        self._log_scene()

    # ------------------------------------------------------------------------------------------
    # Static scene
    # ------------------------------------------------------------------------------------------

    def _log_scene(self) -> None:
        rr, rec, m = self._rr, self.recording, self.mission
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/bs", rr.Points3D([m.bs_m], labels=["BS"], colors=[_BS_RGB], radii=[2.0]), static=True)
        ue_kind = "aerial" if m.ue_aerial else "ground"
        rec.log("world/ue", rr.Points3D([m.ue_m], labels=[f"UE ({ue_kind})"], colors=[_UE_RGB], radii=[2.0]),
                static=True)
        for k, (si, th) in enumerate(zip(m.interference.si_m, self._i_th_dbm, strict=True)):
            rec.log(f"world/si/{k}",
                    rr.Points3D([si], labels=[f"SI {k}  cap {self._cap_text(th)}"], colors=[_SI_RGB], radii=[1.5]),
                    rr.AnyValues(i_th_dbm=float(th),
                                 si_power_dbm=float(np.asarray(m.interference.si_power_dbm).reshape(-1)[k])),
                    static=True)
            names = ["received"] + (["I_th"] if math.isfinite(th) else [])
            colors = [_SI_RGB] + ([_REFERENCE_RGB] if math.isfinite(th) else [])
            widths = [2.0] + ([1.0] if math.isfinite(th) else [])
            rec.log(f"interference/{k}_dbm", rr.SeriesLines(names=[f"SI {k} {n}" for n in names], colors=colors,
                                                            widths=widths), static=True)
        box = m.safety
        lo = np.array([box.geofence_min_m[0], box.geofence_min_m[1], box.altitude_min_m])
        hi = np.array([box.geofence_max_m[0], box.geofence_max_m[1], box.altitude_max_m])
        rec.log("world/geofence", rr.Boxes3D(centers=[(lo + hi) / 2], sizes=[hi - lo], colors=[(150, 150, 150)]),
                static=True)
        rec.log("metrics/max_flow_bps", rr.SeriesLines(names=["max flow R (bit/s)"]), static=True)
        rec.log("metrics/lambda2", rr.SeriesLines(names=["lambda_2"]), static=True)
        for sid in self._sysids:
            rec.log(f"power/{sid}_dbm", rr.SeriesLines(names=[f"UAV {sid} power (dBm)"]), static=True)
        rec.log("power/cap_dbm", rr.SeriesLines(names=["cap p_max"], colors=[_REFERENCE_RGB], widths=[1.0]),
                static=True)

    @staticmethod
    def _cap_text(th_dbm: float) -> str:
        return f"{th_dbm:.1f} dBm" if math.isfinite(th_dbm) else "none"

    # ------------------------------------------------------------------------------------------
    # Per-iteration logging
    # ------------------------------------------------------------------------------------------

    def log_iteration(self, result: IterationLike, time_s: float | None = None, *,
                      sysids: Sequence[int] | None = None, measured_m: NDArray[np.float64] | None = None,
                      measured_max_flow_bps: float | None = None) -> None:
        """Buffer one planner iteration; send the buffer if ``flush_interval_s`` has passed.

        Parameters
        ----------
        result:
            A planner iteration (positions are mission ENU metres, in chain order).
        time_s:
            Mission time of the iteration, seconds; wall time since the logger opened if omitted.
        sysids:
            System ids of the UAVs in ``result``, chain order (default: the mission's). The mission
            loop passes the survivors after a vehicle is lost.
        measured_m:
            ``(n, 3)`` measured positions (mission ENU m) of a flown iteration. When given, the UAV
            entities show where the vehicles are and the planner targets go to
            ``world/uav/<sysid>/target``.
        measured_max_flow_bps:
            A flown iteration's measured max flow (bit/s), logged to ``metrics/max_flow_bps/measured``
            beside the plan's (None or NaN: none).
        """
        if self._closed:
            raise RuntimeError("RerunLogger.log_iteration after close()")
        now = time.monotonic()
        ids = tuple(int(x) for x in (sysids if sysids is not None else self._sysids))
        targets = np.array(result.uav_positions_m, dtype=float).reshape(-1, 3)
        if targets.shape[0] != len(ids):
            raise InputError("IterationResult.uav_positions_m", targets.shape, f"({len(ids)}, 3): one per sysid")
        pos = targets if measured_m is None else np.array(measured_m, dtype=float).reshape(len(ids), 3)
        for sid, p in zip(ids, pos, strict=True):
            self._trail.setdefault(sid, []).append(p)
        interf = np.asarray(result.interference_w, dtype=float).reshape(len(ids), -1)
        with np.errstate(divide="ignore"):
            si_dbm = (np.asarray(w_to_dbm(interf.max(axis=0)), dtype=float).reshape(-1)
                      if interf.shape[0] and interf.shape[1] else np.full(len(self._i_th_dbm), -np.inf))
        row = _Row(iteration=int(result.iteration), time_s=float(now - self._t0) if time_s is None else float(time_s),
                   sysids=ids, positions_m=pos, targets_m=None if measured_m is None else targets,
                   power_dbm=np.array(result.uav_power_dbm, dtype=float).reshape(-1),
                   max_flow_bps=float(result.max_flow_bps),
                   measured_max_flow_bps=math.nan if measured_max_flow_bps is None else float(measured_max_flow_bps),
                   lambda2=float(result.lambda2),
                   hop_rates_bps=np.array(result.hop_rates_bps, dtype=float).reshape(-1),
                   si_interference_dbm=si_dbm, trail_len={sid: len(self._trail[sid]) for sid in ids})
        self._rows.append(row)
        self._last_iteration = row.iteration
        for ev in getattr(result, "events", None) or ():
            self.log_event(str(ev), time_s=row.time_s)
        if now - self._last_flush >= self.flush_interval_s:
            self.flush()

    def log_radio(self, gains_db: dict[int, dict[str, float]], time_s: float | None = None) -> None:
        """Measured against modelled gains: per vehicle ``radio/<sysid>/{measured,nominal,estimate}_db``
        (its strongest SI link, dB) and ``radio/<sysid>/sd_db``, the learned field's uncertainty there."""
        rec = self.recording
        rec.set_time("iteration", sequence=self._last_iteration)
        rec.set_time("time", duration=float(time.monotonic() - self._t0) if time_s is None else float(time_s))
        for sid, row in gains_db.items():
            for key, value in row.items():
                if math.isfinite(value):
                    rec.log(f"radio/{sid}/{key}", self._rr.Scalars(float(value)))

    def log_event(self, text: str, time_s: float | None = None) -> None:
        """A text line on ``events`` at the current iteration (rare, so logged at once)."""
        rec = self.recording
        rec.set_time("iteration", sequence=self._last_iteration)
        rec.set_time("time", duration=float(time.monotonic() - self._t0) if time_s is None else float(time_s))
        rec.log("events", self._rr.TextLog(text))

    def flush(self) -> None:
        """Send every buffered iteration to the recording's sinks as columns (one call per entity)."""
        rows, self._rows = self._rows, []
        self._last_flush = time.monotonic()
        if not rows:
            return
        rr, rec, m = self._rr, self.recording, self.mission

        def index(sel: list[_Row]) -> list[Any]:
            return [rr.TimeColumn("iteration", sequence=np.fromiter((r.iteration for r in sel), np.int64, len(sel))),
                    rr.TimeColumn("time", duration=np.fromiter((r.time_s for r in sel), float, len(sel)))]

        idx = index(rows)
        t = len(rows)
        scalars = descriptor("Scalars", "scalars")
        rec.send_columns("metrics/max_flow_bps", indexes=idx,
                         columns=[column(scalars, "scalar", [r.max_flow_bps for r in rows])])
        flown = [r for r in rows if math.isfinite(r.measured_max_flow_bps)]
        if flown:
            if not self._measured_series:
                rec.log("metrics/max_flow_bps/measured", rr.SeriesLines(names=["max flow R measured (bit/s)"],
                                                                        colors=[_MEASURED_RGB]), static=True)
                self._measured_series = True
            rec.send_columns("metrics/max_flow_bps/measured", indexes=index(flown),
                             columns=[column(scalars, "scalar", [r.measured_max_flow_bps for r in flown])])
        rec.send_columns("metrics/lambda2", indexes=idx,
                         columns=[column(scalars, "scalar", [r.lambda2 for r in rows])])
        rec.send_columns("power/cap_dbm", indexes=idx,
                         columns=[column(scalars, "scalar", np.full(t, float(m.radio.p_max_dbm)))])

        for sid in dict.fromkeys(s for r in rows for s in r.sysids):
            sel = [r for r in rows if sid in r.sysids]
            where = [r.sysids.index(sid) for r in sel]
            n_sel = len(sel)
            pw = np.array([r.power_dbm[i] for r, i in zip(sel, where, strict=True)])
            pos = np.array([r.positions_m[i] for r, i in zip(sel, where, strict=True)])
            trail = np.asarray(self._trail[sid])                     # (L, 3)
            ix = idx if n_sel == t else index(sel)   # the common case: the UAV is in every row
            rec.send_columns(f"power/{sid}_dbm", indexes=ix, columns=[column(scalars, "scalar", pw)])
            if sid not in self._styled:
                # constant styling goes in once, as static data, instead of into every row
                self._styled.add(sid)
                rec.log(f"world/uav/{sid}", rr.Points3D.from_fields(colors=[_UAV_RGB], radii=[1.2]),
                        rr.LineStrips3D.from_fields(colors=[_UAV_RGB], radii=[0.3]), static=True)
            rec.send_columns(
                f"world/uav/{sid}", indexes=ix,
                columns=[column(descriptor("Points3D", "positions"), "position", pos),
                         column(descriptor("Points3D", "labels"), "text", [f"UAV {sid}  {x:.1f} dBm" for x in pw]),
                         trail_column(trail, np.array([r.trail_len[sid] for r in sel]))])
            if all(r.targets_m is not None for r in sel):
                tgt = np.array([r.targets_m[i] for r, i in zip(sel, where, strict=True)])  # type: ignore[index]
                if sid not in self._styled_targets:
                    self._styled_targets.add(sid)
                    rec.log(f"world/uav/{sid}/target", rr.Points3D.from_fields(colors=[_UAV_RGB], radii=[0.5]),
                            static=True)
                rec.send_columns(f"world/uav/{sid}/target", indexes=ix,
                                 columns=[column(descriptor("Points3D", "positions"), "position", tgt)])

        si_dbm = np.stack([r.si_interference_dbm for r in rows])    # (T, M)
        for k, th in enumerate(self._i_th_dbm):
            recv = si_dbm[:, k]
            if math.isfinite(th):
                scal = column(scalars, "scalar", np.column_stack([recv, np.full(t, th)]), np.full(t, 2))
            else:
                scal = column(scalars, "scalar", recv)
            rec.send_columns(f"interference/{k}_dbm", indexes=idx, columns=[scal])
            rec.send_columns(f"world/si/{k}", indexes=idx,
                             columns=rr.AnyValues.columns(interference_dbm=recv, margin_db=th - recv))

        # hop k joins node k and k+1 with 0 = BS, 1..n = UAVs in chain order, n+1 = UE
        hops = np.array([r.hop_rates_bps.shape[0] for r in rows])
        for r, h in zip(rows, hops, strict=True):
            if h != r.positions_m.shape[0] + 1:
                raise InputError("IterationResult.hop_rates_bps", (h,),
                                 f"({r.positions_m.shape[0] + 1},) chain hop rates")
        if np.all(hops == hops[0]):
            # every row has the same chain (no vehicle lost in this batch): one vectorized pass
            pos = np.stack([r.positions_m for r in rows])                                # (T, n, 3)
            nodes = np.concatenate([np.broadcast_to(m.bs_m, (t, 1, 3)), pos,
                                    np.broadcast_to(m.ue_m, (t, 1, 3))], axis=1)          # (T, n+2, 3)
            rates = np.stack([r.hop_rates_bps for r in rows])                            # (T, H)
            seg = np.stack([nodes[:, :-1], nodes[:, 1:]], axis=2).reshape(-1, 2, 3)
            colors = hop_colors(rates).reshape(-1, 3)
            bott = np.argmin(rates, axis=1)
        else:
            segs, cols, bott_l = [], [], []
            for r in rows:
                nd = np.vstack([m.bs_m, r.positions_m, m.ue_m])
                segs.append(np.stack([nd[:-1], nd[1:]], axis=1))
                cols.append(hop_colors(r.hop_rates_bps))
                bott_l.append(int(np.argmin(r.hop_rates_bps)))
            seg, colors, bott = np.concatenate(segs), np.concatenate(cols), np.array(bott_l)
            rates = None
        starts = np.concatenate([[0], np.cumsum(hops)[:-1]])
        radii = np.full(int(hops.sum()), 0.4)
        radii[starts + bott] = 1.0
        flat_rates = rates.reshape(-1) if rates is not None else np.concatenate([r.hop_rates_bps for r in rows])
        labels = [format_rate(x) for x in flat_rates]
        for k in starts + bott:
            labels[k] = "bottleneck " + labels[k]
        rec.send_columns("world/links", indexes=idx,
                         columns=[strip_column(seg, np.arange(0, 2 * seg.shape[0] + 1, 2, dtype=np.int64), hops),
                                  column(descriptor("LineStrips3D", "colors"), "color", colors, hops),
                                  column(descriptor("LineStrips3D", "radii"), "radius", radii, hops),
                                  column(descriptor("LineStrips3D", "labels"), "text", labels, hops)])

    def close(self) -> None:
        """Flush, then finish the recording so the ``.rrd`` file is complete (rr.script_teardown's role)."""
        if self._closed:
            return
        self.flush()
        try:
            self.recording.flush()
        except RuntimeError as exc:  # a live viewer that went away (or never came): the file sink is written
            print(f"skyrelay: rerun viewer: {str(exc).splitlines()[0]}", file=sys.stderr)
        self.recording.disconnect()
        self._closed = True

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# Command line (the shape of rr.script_add_args / rr.script_setup)
# ----------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--rrd FILE``, ``--spawn`` and ``--connect [URL]`` to a subcommand's parser."""
    group = parser.add_argument_group("visual log (rerun)")
    group.add_argument("--rrd", metavar="FILE", type=Path, default=None,
                       help="save a rerun recording of the mission to FILE (.rrd)")
    group.add_argument("--spawn", action="store_true",
                       help="open the rerun viewer and stream the mission to it")
    group.add_argument("--connect", metavar="URL", nargs="?", const="", default=None,
                       help="stream the mission live to a running rerun viewer or relay (`rerun`, or "
                            f"`rerun --serve-relay`) at URL (default {DEFAULT_CONNECT_URL})")


def logger_from_args(args: argparse.Namespace, mission: Mission) -> RerunLogger | None:
    """The logger that ``--rrd`` / ``--spawn`` ask for, or ``None`` when neither is given."""
    rrd: Path | None = getattr(args, "rrd", None)
    spawn: bool = bool(getattr(args, "spawn", False))
    connect: str | None = getattr(args, "connect", None)
    if rrd is None and not spawn and connect is None:
        return None
    if rrd is not None and rrd.suffix != ".rrd":
        raise InputError("--rrd", str(rrd), "a file name ending in .rrd")
    return RerunLogger(mission, rrd_path=rrd, spawn=spawn, connect=connect)
