"""Geodetic positions and sites files in a mission (controller/model/geodetic_input.py).

- ``missions/field_geodetic.toml`` (lat/lon, SIs from a GeoJSON file) loads to the nodes of its ENU
  twin ``missions/field_enu.toml`` within a millimetre, caps per site included, and its model run
  (``skyrelay sim``, the default objective) visits the twin's placements within 1 cm;
- ``agl_m`` is above the origin's altitude, ``alt_m`` AMSL, both through frames.py's exact transform;
- a CSV of sites with per-site caps and powers, and a default from the mission for blank cells;
- every bad input is one line naming the dotted key: a bad file, a point beyond 100 km, a missing
  column or coordinate, an unknown key.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support.bad_input import assert_one_line_error, run_cli

from controller.core.errors import InputError
from controller.core.frames import GeoOrigin
from controller.model.mission import load_mission

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ROOT / "missions"
ORIGIN = GeoOrigin(35.7275, -78.6960, 100.0)

HEAD = """\
[mission]
origin = { lat_deg = 35.7275, lon_deg = -78.6960, alt_m = 100.0 }
[nodes]
bs_m = BS
ue_m = [200.0, 0.0, 25.0]
[interference]
INTERFERENCE
[uavs]
initial_m = [[100.0, 0.0, 20.0]]
"""


def _mission(tmp_path: Path, bs: str = "[0.0, 0.0, 15.0]", interference: str = "si_m = []",
             files: dict[str, str] | None = None) -> Path:
    for name, text in (files or {}).items():
        (tmp_path / name).write_text(text)
    path = tmp_path / "m.toml"
    path.write_text(HEAD.replace("BS", bs).replace("INTERFERENCE", interference))
    return path


def _geo(enu: list[float]) -> tuple[float, float, float]:
    lat, lon, alt = ORIGIN.enu_to_geodetic(np.array(enu))
    return float(lat), float(lon), float(alt)


def _error(path: Path) -> str:
    with pytest.raises(InputError) as info:
        load_mission(path)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_the_geodetic_example_is_its_enu_twin() -> None:
    enu = load_mission(MISSIONS / "field_enu.toml")
    geo = load_mission(MISSIONS / "field_geodetic.toml")
    for name in ("bs_m", "ue_m", "uav_initial_m"):
        np.testing.assert_allclose(getattr(geo, name), getattr(enu, name), atol=1e-3)
    np.testing.assert_allclose(geo.interference.si_m, enu.interference.si_m, atol=1e-3)
    np.testing.assert_array_equal(geo.interference.i_th_dbm, enu.interference.i_th_dbm)
    np.testing.assert_array_equal(geo.interference.si_power_dbm, enu.interference.si_power_dbm)


def test_the_geodetic_examples_model_run_is_its_enu_twins(tmp_path: Path) -> None:
    """Algorithm 1 under the default objective, every iteration: the same placements within 1 cm."""
    runs = {}
    for name in ("enu", "geodetic"):
        out = tmp_path / f"{name}.json"
        rc, _, err = run_cli(["sim", str(MISSIONS / f"field_{name}.toml"), "--out", str(out)])
        assert rc == 0, err
        runs[name] = json.loads(out.read_text())
    enu, geo = runs["enu"], runs["geodetic"]
    assert geo["objective"] == enu["objective"] == "flow" and geo["iterations"] == enu["iterations"] >= 2
    assert [h["iteration"] for h in geo["history"]] == [h["iteration"] for h in enu["history"]]
    for g, e in zip(geo["history"], enu["history"], strict=True):
        assert np.linalg.norm(np.subtract(g["uav_positions_m"], e["uav_positions_m"]), axis=1).max() < 0.01
    assert np.linalg.norm(np.subtract(geo["uav_positions_m"], enu["uav_positions_m"]), axis=1).max() < 0.01
    assert geo["max_flow_bps"] == pytest.approx(enu["max_flow_bps"], rel=1e-6)
    assert geo["caps_hold"] is enu["caps_hold"] is True


def test_agl_is_above_the_origin_and_alt_is_amsl(tmp_path: Path) -> None:
    lat, lon, _ = _geo([150.0, -80.0, 0.0])
    agl = load_mission(_mission(tmp_path, bs=f"{{ lat_deg = {lat!r}, lon_deg = {lon!r}, agl_m = 15.0 }}"))
    amsl = load_mission(_mission(tmp_path, bs=f"{{ lat_deg = {lat!r}, lon_deg = {lon!r}, alt_m = 115.0 }}"))
    np.testing.assert_allclose(agl.bs_m, amsl.bs_m, atol=1e-9)
    # 15 m above the origin's altitude, 170 m away: the ENU z is 15 m less the earth's curvature (d^2 / 2R),
    # and the local vertical there leans by d / R (0.4 mm horizontally at 15 m up)
    np.testing.assert_allclose(agl.bs_m[:2], [150.0, -80.0], atol=1e-3)
    drop_m = (150.0**2 + 80.0**2) / (2 * 6_371_000.0)
    assert agl.bs_m[2] == pytest.approx(15.0 - drop_m, abs=2e-4)


def test_enu_lists_and_geodetic_tables_mix_in_one_list(tmp_path: Path) -> None:
    lat, lon, alt = _geo([70.0, 55.0, 20.0])
    m = load_mission(_mission(tmp_path, interference=f"si_m = [[40.0, -30.0, 20.0], {{ lat_deg = {lat!r}, "
                              f"lon_deg = {lon!r}, alt_m = {alt!r} }}, [110.0, -20.0, 18.0]]"))
    np.testing.assert_allclose(m.interference.si_m, [[40.0, -30.0, 20.0], [70.0, 55.0, 20.0], [110.0, -20.0, 18.0]],
                               atol=1e-6)


def test_sites_from_csv_with_per_site_values_and_a_mission_default(tmp_path: Path) -> None:
    rows = [[40.0, -30.0, 20.0], [70.0, 55.0, 18.0], [110.0, -20.0, 20.0]]
    lines = ["Latitude,Longitude,agl_m,i_th_dbm,si_power_dbm"]
    for k, p in enumerate(rows):
        lat, lon, _ = _geo([p[0], p[1], 0.0])
        lines.append(f"{lat!r},{lon!r},{p[2]},{['-31', '', 'inf'][k]},{['27', '28', ''][k]}")
    path = _mission(tmp_path, interference='sites = "s.csv"\ni_th_dbm = -45.0\nsi_power_dbm = 33.0',
                    files={"s.csv": "\ufeff" + "\n".join(lines) + "\n"})  # as a spreadsheet saves it
    m = load_mission(path)
    np.testing.assert_allclose(m.interference.si_m[:, :2], np.array(rows)[:, :2], atol=1e-3)  # the vertical leans
    np.testing.assert_array_equal(m.interference.i_th_dbm, [-31.0, -45.0, np.inf])
    np.testing.assert_array_equal(m.interference.si_power_dbm, [27.0, 28.0, 33.0])


def test_a_sites_path_is_relative_to_the_mission_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sub = tmp_path / "sub"
    sub.mkdir()
    lat, lon, alt = _geo([50.0, 50.0, 20.0])
    geojson = ('{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": null, '
               f'"geometry": {{"type": "Point", "coordinates": [{lon!r}, {lat!r}, {alt!r}]}}}}]}}')
    path = _mission(sub, interference='sites = "s.geojson"', files={"s.geojson": geojson})
    monkeypatch.chdir(tmp_path)
    m = load_mission(Path("sub") / path.name)
    np.testing.assert_allclose(m.interference.si_m, [[50.0, 50.0, 20.0]], atol=1e-6)
    assert m.interference.i_th_dbm.tolist() == [-30.0]  # the mission's default applies to every site


@pytest.mark.parametrize(("bs", "interference", "files", "key", "expected"), [
    ("{ lat_deg = 36.8, lon_deg = -78.696, alt_m = 100.0 }", "si_m = []", {}, "nodes.bs_m",
     "within 100000 m of mission.origin"),
    ("{ lat_deg = 35.7275, lon_deg = -78.696 }", "si_m = []", {}, "nodes.bs_m", "exactly one of alt_m or agl_m"),
    ("{ lat_deg = 95.0, lon_deg = -78.696, agl_m = 1.0 }", "si_m = []", {}, "nodes.bs_m.lat_deg", "[-90, 90]"),
    ("{ lat_deg = 35.7275, lon = -78.696, agl_m = 1.0 }", "si_m = []", {}, "nodes.bs_m.lon", "no such key"),
    ("[0.0, 0.0, 15.0]", "si_m = [[1.0, 2.0, 3.0], { lat_deg = 35.7275, lon_deg = 'x', agl_m = 1.0 }]", {},
     "interference.si_m[1].lon_deg", "a finite number"),
    ("[0.0, 0.0, 15.0]", 'sites = "missing.geojson"', {}, "interference.sites", "an existing GeoJSON file"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.txt"', {"s.txt": ""}, "interference.sites", ".geojson, .json or .csv"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.geojson"', {"s.geojson": "{not json"}, "interference.sites",
     "valid GeoJSON"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.geojson"', {"s.geojson": '{"type": "Feature"}'}, "interference.sites",
     "a GeoJSON FeatureCollection"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.geojson"', {"s.geojson": '{"type": "FeatureCollection", "features": '
     '[{"type": "Feature", "geometry": {"type": "Point", "coordinates": [-78.696, 35.7275]}}]}'},
     "interference.sites[0].geometry", "properties.alt_m or properties.agl_m"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.geojson"', {"s.geojson": '{"type": "FeatureCollection", "features": '
     '[{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}}]}'},
     "interference.sites[0].geometry", "a GeoJSON Point"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"', {"s.csv": "lat_deg,alt_m\n35.7,120\n"}, "interference.sites",
     "a lon_deg column"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"', {"s.csv": "lat,lon\n35.7,-78.7\n"}, "interference.sites",
     "exactly one of an alt_m column"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"', {"s.csv": "lat,lon,agl_m\n35.7275,-78.696,abc\n"},
     "interference.sites[0].agl_m", "a finite number"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"', {"s.csv": "lat,lon,agl_m\n35.7275,-70.0,20\n"},
     "interference.sites[0]", "within 100000 m of mission.origin"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"\nsi_m = []', {"s.csv": "lat,lon,agl_m\n"}, "interference.sites",
     "either interference.sites or interference.si_m"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"', {"s.csv": "lat,lon,agl_m,i_th_dbm\n35.7275,-78.6959,20,-40\n"
     "35.7276,-78.6959,20,\n"}, "interference.sites[1].i_th_dbm", "interference.i_th_dbm as the default"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"\ni_th_dbm = [-40.0]', {"s.csv": "lat,lon,agl_m,i_th_dbm\n"
     "35.7275,-78.6959,20,-40\n"}, "interference.i_th_dbm", "one number"),
])
def test_bad_geodetic_input_is_one_line_naming_the_key(tmp_path: Path, bs: str, interference: str,
                                                       files: dict[str, str], key: str, expected: str) -> None:
    text = _error(_mission(tmp_path, bs=bs, interference=interference, files=files))
    assert text.startswith(f"{tmp_path / 'm.toml'}: {key} = ") and expected in text, text


@pytest.mark.parametrize(("bs", "interference", "files", "key", "value"), [
    ("[0.0, 0.0, 15.0]", 'sites = "s.geojson"', {"s.geojson": "{not json"}, "interference.sites", "s.geojson"),
    ("{ lat_deg = 36.8, lon_deg = -78.696, alt_m = 100.0 }", "si_m = []", {}, "nodes.bs_m", "36.8"),
    ("[0.0, 0.0, 15.0]", 'sites = "s.csv"', {"s.csv": "lat_deg,alt_m\n35.7,120\n"}, "interference.sites",
     "s.csv"),
])
@pytest.mark.parametrize("command", ["sim", "run"])
def test_the_commands_refuse_bad_geodetic_input_in_one_line(tmp_path: Path, bs: str, interference: str,
                                                            files: dict[str, str], key: str, value: str,
                                                            command: str) -> None:
    """What a user meets: exit 2, one line naming the key and the value, nothing written, nothing flown."""
    out = tmp_path / "r.json"
    rc, _, err = run_cli([command, str(_mission(tmp_path, bs=bs, interference=interference, files=files)),
                          "--out", str(out)])
    assert_one_line_error(rc, err, key, value)
    assert not out.exists()


def test_the_validation_still_checks_the_converted_values(tmp_path: Path) -> None:
    # a site right at the UAV's initial position: the mission's own check names the UAV and the SI
    lat, lon, alt = _geo([100.0, 0.0, 20.0])
    text = _error(_mission(tmp_path, interference=f"si_m = [{{ lat_deg = {lat!r}, lon_deg = {lon!r}, "
                           f"alt_m = {alt!r} }}]"))
    assert "uavs.initial_m[0]" in text and "SI 0" in text


def test_a_bad_origin_is_reported_as_the_origin(tmp_path: Path) -> None:
    path = _mission(tmp_path, bs="{ lat_deg = 35.7275, lon_deg = -78.696, agl_m = 15.0 }")
    path.write_text(path.read_text().replace("lat_deg = 35.7275, lon_deg = -78.6960", "lat_deg = 135.0, "
                                             "lon_deg = -78.6960"))
    assert "mission.origin.lat_deg = 135.0" in _error(path)
