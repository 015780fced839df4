"""``skyrelay export`` of a real flight, read back by real parsers and converted back to the mission frame.

One short flight of ``missions/field_geodetic.toml`` on the embedded mock, then:

- GeoJSON through the ``geojson`` library (valid objects, RFC 7946 rings), KML through an XML parser
  (every element in the KML 2.2 namespace), the plan against QGroundControl's loader rules (the keys,
  types and versions PlanMasterController, MissionController, GeoFenceController, QGCFencePolygon and
  RallyPointController check);
- the GeoJSON and the KML opened by GDAL (through pyogrio: the GeoJSON and LIBKML drivers QGIS and
  ogr2ogr read them with), every feature's role, fields and vertices as GDAL returns them;
- every exported point, converted back through ``frames.py``, is the result's (final placement,
  BS, UE, SIs with their caps, geofence corners) or the flight log's (tracks) within 1 cm.
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import geojson  # type: ignore[import-untyped]
import numpy as np
import pyogrio  # type: ignore[import-untyped]
import pytest
from pyogrio.raw import read as ogr_read  # type: ignore[import-untyped]

from controller.__main__ import main
from controller.core.frames import GeoOrigin
from controller.record.flight_log import read_flight_log
from controller.record.geo_export import KML_NS

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ROOT / "missions"
ITERATIONS = 2
CM = 0.01

pytestmark = pytest.mark.timeout(300)


class Flight:
    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.result_path = folder / "result.json"
        self.log_path = folder / "flight.jsonl"
        self.result: dict[str, Any] = json.loads(self.result_path.read_text())
        self.log = read_flight_log(self.log_path)
        o = self.result["origin"]
        self.origin = GeoOrigin(o["lat_deg"], o["lon_deg"], o["alt_m"])

    def export(self, fmt: str, *extra: str) -> bytes:
        out = self.folder / f"out-{fmt}-{len(extra)}"
        assert main(["export", str(self.result_path), "--format", fmt, "--log", str(self.log_path),
                     "--out", str(out), *extra]) == 0
        return out.read_bytes()

    def enu(self, lat: float, lon: float, alt: float) -> np.ndarray:
        return self.origin.geodetic_to_enu([lat, lon, alt])

    def track(self, sysid: int) -> np.ndarray:
        its = [r for r in self.log if r["kind"] == "iteration"]
        pts = [r["measured_m"][r["sysids"].index(sysid)] for r in its]
        final = self.result["measured_uav_positions_m"][self.result["sysids"].index(sysid)]
        return np.array([*pts, final])

    def fence_corners_m(self) -> np.ndarray:
        (x0, y0), (x1, y1) = self.result["safety"]["geofence_min_m"], self.result["safety"]["geofence_max_m"]
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Flight:
    folder = tmp_path_factory.mktemp("export")
    shutil.copy(MISSIONS / "field_sites.geojson", folder)
    mission = folder / "mission.toml"
    mission.write_text((MISSIONS / "field_geodetic.toml").read_text().replace('end_action = "land"',
                                                                              'end_action = "hold"'))
    assert main(["run", str(mission), "--out", str(folder / "result.json"), "--log", str(folder / "flight.jsonl"),
                 "--max-iterations", str(ITERATIONS)]) == 0
    return Flight(folder)


def test_geojson_parses_with_the_geojson_library_and_round_trips(flight: Flight, monkeypatch: pytest.MonkeyPatch
                                                                 ) -> None:
    # the library rounds parsed coordinates to 6 decimals (0.1 m) unless told otherwise; we write 9
    monkeypatch.setattr(geojson.geometry, "DEFAULT_PRECISION", 9)
    doc = geojson.loads(flight.export("geojson").decode())
    assert isinstance(doc, geojson.FeatureCollection) and doc.is_valid, doc.errors()
    by_role: dict[str, list[Any]] = {}
    for feat in doc["features"]:
        assert isinstance(feat, geojson.Feature) and feat.is_valid, feat.errors()
        by_role.setdefault(feat["properties"]["role"], []).append(feat)
    r = flight.result

    def enu(feat: Any) -> np.ndarray:
        lon, lat, alt = feat["geometry"]["coordinates"]
        return flight.enu(lat, lon, alt)

    assert np.linalg.norm(enu(by_role["bs"][0]) - r["bs"]) < CM
    assert np.linalg.norm(enu(by_role["ue"][0]) - r["ue"]) < CM
    uavs = by_role["uav"]
    assert [f["properties"]["sysid"] for f in uavs] == r["sysids"]
    for feat, pos in zip(uavs, r["measured_uav_positions_m"], strict=True):
        assert np.linalg.norm(enu(feat) - pos) < CM
    assert [f["properties"]["i_th_dbm"] for f in by_role["si"]] == r["i_th_dbm"]
    for feat, pos in zip(by_role["si"], r["si"], strict=True):
        assert np.linalg.norm(enu(feat) - pos) < CM
    tracks = {f["properties"]["sysid"]: f for f in by_role["track"]}
    assert sorted(tracks) == sorted(r["sysids"])
    for sysid, feat in tracks.items():
        pts = np.array([flight.enu(lat, lon, alt) for lon, lat, alt in feat["geometry"]["coordinates"]])
        expected = flight.track(sysid)
        assert pts.shape == expected.shape == (ITERATIONS + 1, 3)
        assert np.abs(pts - expected).max() < CM
    ring = by_role["geofence"][0]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) == 5
    corners = np.array([flight.enu(lat, lon, flight.origin.alt_m)[:2] for lon, lat in ring[:4]])
    assert np.abs(corners - flight.fence_corners_m()).max() < CM


def _kml_placemarks(root: ET.Element) -> dict[str, list[ET.Element]]:
    out: dict[str, list[ET.Element]] = {}
    for pm in root.iter(f"{{{KML_NS}}}Placemark"):
        data = {d.get("name"): d.findtext(f"{{{KML_NS}}}value") for d in pm.iter(f"{{{KML_NS}}}Data")}
        out.setdefault(str(data["role"]), []).append(pm)
    return out


def _kml_points(pm: ET.Element) -> list[tuple[float, ...]]:
    text = pm.findtext(f".//{{{KML_NS}}}coordinates")
    assert text is not None
    return [tuple(float(c) for c in tup.split(",")) for tup in text.split()]


def test_kml_parses_as_kml_2_2_and_round_trips(flight: Flight) -> None:
    data = flight.export("kml")
    assert data.startswith(b'<?xml version="1.0" encoding="UTF-8"?>')
    root = ET.fromstring(data)
    assert root.tag == f"{{{KML_NS}}}kml"
    assert all(el.tag.startswith(f"{{{KML_NS}}}") for el in root.iter())  # nothing outside the KML namespace
    for mode in root.iter(f"{{{KML_NS}}}altitudeMode"):
        assert mode.text in ("absolute", "clampToGround")
    pms = _kml_placemarks(root)
    r = flight.result
    (lon, lat, alt), = _kml_points(pms["bs"][0])
    assert np.linalg.norm(flight.enu(lat, lon, alt) - r["bs"]) < CM
    for pm, pos in zip(pms["uav"], r["measured_uav_positions_m"], strict=True):
        (lon, lat, alt), = _kml_points(pm)
        assert np.linalg.norm(flight.enu(lat, lon, alt) - pos) < CM
    caps = []
    for pm, pos in zip(pms["si"], r["si"], strict=True):
        (lon, lat, alt), = _kml_points(pm)
        assert np.linalg.norm(flight.enu(lat, lon, alt) - pos) < CM
        caps.append(float(str(next(d.findtext(f"{{{KML_NS}}}value") for d in pm.iter(f"{{{KML_NS}}}Data")
                                   if d.get("name") == "i_th_dbm"))))
    assert caps == r["i_th_dbm"]
    for pm, sysid in zip(pms["track"], r["sysids"], strict=True):
        pts = np.array([flight.enu(lat, lon, alt) for lon, lat, alt in _kml_points(pm)])
        assert np.abs(pts - flight.track(sysid)).max() < CM
    ring = _kml_points(pms["geofence"][0])
    assert ring[0] == ring[-1] and len(ring) == 5
    corners = np.array([flight.enu(lat, lon, flight.origin.alt_m)[:2] for lon, lat, _ in ring[:4]])
    assert np.abs(corners - flight.fence_corners_m()).max() < CM


def _check_qgc_plan(plan: dict[str, Any]) -> None:
    """The checks QGroundControl's loaders make on a .plan (src/MissionManager), as assertions."""
    assert plan["fileType"] == "Plan" and plan["version"] == 1 and isinstance(plan["groundStation"], str)
    m = plan["mission"]
    assert m["version"] == 2
    for key in ("firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed", "globalPlanAltitudeMode"):
        assert isinstance(m[key], (int, float)) and not isinstance(m[key], bool), key
    home = m["plannedHomePosition"]
    assert len(home) == 3 and all(isinstance(v, float) for v in home)
    assert m["items"], "a plan must contain at least one mission item"
    for k, item in enumerate(m["items"]):
        assert item["type"] == "SimpleItem" and item["doJumpId"] == k + 1
        assert isinstance(item["autoContinue"], bool) and isinstance(item["command"], int)
        assert isinstance(item["frame"], int) and len(item["params"]) == 7
        assert item["AltitudeMode"] in (0, 1, 2, 3, 4) and isinstance(item["Altitude"], float)
    fence = plan["geoFence"]
    assert fence["version"] == 2 and isinstance(fence["circles"], list) and isinstance(fence["polygons"], list)
    for poly in fence["polygons"]:
        assert poly["version"] == 1 and isinstance(poly["inclusion"], bool)
        assert len(poly["polygon"]) >= 3 and all(len(p) == 2 for p in poly["polygon"])
    rally = plan["rallyPoints"]
    assert rally["version"] == 2 and isinstance(rally["points"], list)


def test_plan_has_qgroundcontrols_layout_and_round_trips(flight: Flight) -> None:
    plan = json.loads(flight.export("plan"))
    _check_qgc_plan(plan)
    r = flight.result
    items = plan["mission"]["items"]
    assert [it["command"] for it in items] == [16] * len(r["sysids"])  # NAV_WAYPOINT at each relay, chain order
    for item, pos in zip(items, r["measured_uav_positions_m"], strict=True):
        assert item["frame"] == 0 and item["AltitudeMode"] == 2  # MAV_FRAME_GLOBAL, m AMSL
        lat, lon, alt = item["params"][4:7]
        assert alt == item["Altitude"] and np.linalg.norm(flight.enu(lat, lon, alt) - pos) < CM
    assert plan["mission"]["plannedHomePosition"] == [flight.origin.lat_deg, flight.origin.lon_deg,
                                                      flight.origin.alt_m]
    (poly,) = plan["geoFence"]["polygons"]
    assert poly["inclusion"] is True
    corners = np.array([flight.enu(lat, lon, flight.origin.alt_m)[:2] for lat, lon in poly["polygon"]])
    assert np.abs(corners - flight.fence_corners_m()).max() < CM


def test_plan_of_one_vehicle_is_its_flown_route(flight: Flight) -> None:
    sysid = flight.result["sysids"][2]
    plan = json.loads(flight.export("plan", "--sysid", str(sysid)))
    _check_qgc_plan(plan)
    pts = np.array([flight.enu(*it["params"][4:7]) for it in plan["mission"]["items"]])
    assert np.abs(pts - flight.track(sysid)).max() < CM


def _wkb_vertices(wkb: bytes) -> np.ndarray:
    """The vertices ``(k, 3)`` (lon, lat, alt; alt NaN for 2D) of a WKB Point, LineString or Polygon (all rings)."""
    order = "<" if wkb[0] == 1 else ">"
    (kind,) = struct.unpack_from(order + "I", wkb, 1)
    if kind & 0x80000000:  # GDAL's 2.5D flag
        base, dim = kind & 0xFF, 3
    else:  # ISO: 1001 Point Z, 1002 LineString Z, ...
        base, dim = kind % 1000, 3 if kind // 1000 in (1, 3) else 2
    at = 5

    def points(n: int) -> list[tuple[float, ...]]:
        nonlocal at
        vals = struct.unpack_from(order + "d" * (n * dim), wkb, at)
        at += 8 * n * dim
        return [tuple(vals[k * dim:(k + 1) * dim]) + ((np.nan,) if dim == 2 else ()) for k in range(n)]

    def count() -> int:
        nonlocal at
        (n,) = struct.unpack_from(order + "I", wkb, at)
        at += 4
        return int(n)

    if base == 1:
        out = points(1)
    elif base == 2:
        out = points(count())
    elif base == 3:
        out = [p for _ in range(count()) for p in points(count())]
    else:
        raise AssertionError(f"unexpected WKB geometry type {kind}")
    return np.array(out, dtype=float)


def _gdal_features(path: Path) -> dict[str, list[tuple[dict[str, Any], np.ndarray]]]:
    """Every feature GDAL reads from ``path``, by its ``role`` field: (fields, vertices lon/lat/alt)."""
    out: dict[str, list[tuple[dict[str, Any], np.ndarray]]] = {}
    for layer, _ in pyogrio.list_layers(path):
        meta, _, geoms, values = ogr_read(path, layer=layer)
        assert meta["crs"] == "EPSG:4326"
        names = list(meta["fields"])
        for k, wkb in enumerate(geoms):
            fields = {n: values[j][k] for j, n in enumerate(names)}
            out.setdefault(str(fields["role"]), []).append((fields, _wkb_vertices(bytes(wkb))))
    return out


@pytest.mark.parametrize(("fmt", "driver"), [("geojson", "GeoJSON"), ("kml", "LIBKML")])
def test_gdal_opens_the_geojson_and_the_kml_and_reads_every_position_back(flight: Flight, tmp_path: Path, fmt: str,
                                                                           driver: str) -> None:
    path = tmp_path / f"export.{fmt}"
    path.write_bytes(flight.export(fmt))
    assert pyogrio.read_info(path, layer=pyogrio.list_layers(path)[0][0])["driver"] == driver
    feats = _gdal_features(path)
    r = flight.result

    def enu(vertices: np.ndarray) -> np.ndarray:
        return np.array([flight.enu(lat, lon, alt) for lon, lat, alt in vertices])

    (bs,), (ue,) = feats["bs"], feats["ue"]
    assert np.linalg.norm(enu(bs[1])[0] - r["bs"]) < CM and np.linalg.norm(enu(ue[1])[0] - r["ue"]) < CM
    uavs = feats["uav"]
    assert [int(float(f["sysid"])) for f, _ in uavs] == r["sysids"]
    for (_, xyz), pos in zip(uavs, r["measured_uav_positions_m"], strict=True):
        assert np.linalg.norm(enu(xyz)[0] - pos) < CM
    sis = feats["si"]
    assert [float(f["i_th_dbm"]) for f, _ in sis] == r["i_th_dbm"]
    for (_, xyz), pos in zip(sis, r["si"], strict=True):
        assert np.linalg.norm(enu(xyz)[0] - pos) < CM
    tracks = {int(float(f["sysid"])): xyz for f, xyz in feats["track"]}
    assert sorted(tracks) == sorted(r["sysids"])
    for sysid, xyz in tracks.items():
        assert np.abs(enu(xyz) - flight.track(sysid)).max() < CM
    (_, ring), = feats["geofence"]
    assert len(ring) == 5 and np.array_equal(ring[0], ring[-1], equal_nan=True)
    corners = np.array([flight.enu(lat, lon, flight.origin.alt_m)[:2] for lon, lat, _ in ring[:4]])
    assert np.abs(corners - flight.fence_corners_m()).max() < CM


def test_the_committed_examples_parse(monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/examples: the paper mission's plan, KML and GeoJSON as ``skyrelay export`` wrote them."""
    examples = ROOT / "docs" / "examples"
    plan = json.loads((examples / "paper.plan").read_text())
    _check_qgc_plan(plan)
    assert len(plan["mission"]["items"]) == 8 and len(plan["geoFence"]["polygons"]) == 1
    root = ET.fromstring((examples / "paper.kml").read_bytes())
    assert root.tag == f"{{{KML_NS}}}kml" and all(el.tag.startswith(f"{{{KML_NS}}}") for el in root.iter())
    pms = _kml_placemarks(root)
    assert len(pms["uav"]) == 8 and len(pms["si"]) == 7 and len(pms["track"]) == 8
    monkeypatch.setattr(geojson.geometry, "DEFAULT_PRECISION", 9)
    doc = geojson.loads((examples / "paper.geojson").read_text())
    assert doc.is_valid, doc.errors()
    for name, driver in (("paper.kml", "LIBKML"), ("paper.geojson", "GeoJSON")):  # and GDAL opens both
        path = examples / name
        assert pyogrio.read_info(path, layer=pyogrio.list_layers(path)[0][0])["driver"] == driver
        feats = _gdal_features(path)
        assert len(feats["uav"]) == 8 and len(feats["si"]) == 7 and len(feats["track"]) == 8, name
