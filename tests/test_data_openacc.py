"""OpenACC loader: platoon CSVs with metadata lines, known pairs, gaps and NaN stretches."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from editfollower.core.errors import DataError
from editfollower.data import extract_events, load_events
from editfollower.data.common import Criteria
from editfollower.data.openacc import classify, discover, fill_short_gaps, is_data_file, load_unit
from editfollower.data.openacc_vehicles import read_lengths

METADATA = [
    "Date,04,07,2019,,,,,,",
    "Vehicle_order,Tesla Model 3,Audi A6,BMW X5,,,,,",
    "Number_of_vehicles,3,,,,,,,,",
    "ACC,1,,,,,,,,",
    "Distance_setting,shortest,,,,,,,,",
]
N_ROWS = 300
T0 = 1200.0  # [s] the database's common time frame does not start at 0


def platoon(n_rows: int = N_ROWS, n: int = 3, positions: str = "ENU") -> dict[str, np.ndarray]:
    """Columns of an n-vehicle platoon driving east; vehicle i at speed 20 - i m/s plus a slow wave."""
    t = T0 + 0.1 * np.arange(n_rows)
    cols: dict[str, np.ndarray] = {"Time": t}
    for i in range(1, n + 1):
        tau = t - T0
        speed = 21.0 - i + np.sin(tau / 3.0)
        east = 500.0 - 30.0 * i + (21.0 - i) * tau - 3.0 * np.cos(tau / 3.0)  # integral of speed
        cols[f"Speed{i}"] = speed
        if positions == "ENU":
            cols[f"E{i}"], cols[f"N{i}"], cols[f"U{i}"] = east, np.full(n_rows, 12.0), np.full(n_rows, 210.0)
        else:  # radians, as the database's notes say
            lat0 = math.radians(45.8)
            cols[f"Lat{i}"] = np.full(n_rows, lat0)
            cols[f"Lon{i}"] = math.radians(8.6) + east / (6_371_000.0 * math.cos(lat0))
            cols[f"Alt{i}"] = np.full(n_rows, 210.0)
        cols[f"Driver{i}"] = np.array(["Human" if i == 1 else "ACC"] * n_rows, dtype=object)
        if i < n:
            cols[f"IVS{i}"] = np.full(n_rows, 20.0 + i)  # IVS1 = 21 m, IVS2 = 22 m
    return cols


def write(path: Path, cols: dict[str, np.ndarray], metadata: list[str] = METADATA) -> Path:
    """Write the platoon as the database does: metadata lines, header, one row per 0.1 s."""
    names = list(cols)
    lines = [*metadata, ",".join(names)]
    for r in range(len(cols["Time"])):
        fields = []
        for name in names:
            value = cols[name][r]
            if isinstance(value, str):
                fields.append(value)
            elif value is None or not np.isfinite(value):
                fields.append("")
            else:
                fields.append(repr(float(value)))
        lines.append(",".join(fields))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_three_vehicle_platoon_gives_two_pair_events(tmp_path):
    cols = platoon()
    (tmp_path / "AstaZero").mkdir()
    events = load_unit(write(tmp_path / "AstaZero" / "ASta_040719_platoon5.csv", cols), Criteria())
    assert [(e.follower_id, e.leader_id) for e in events] == [("2_Audi_A6", "1_Tesla_Model_3"),
                                                              ("3_BMW_X5", "2_Audi_A6")]  # fmt: skip
    first, second = events
    assert first.event_id == "openacc/AstaZero/ASta_040719_platoon5/2_Audi_A6-1_Tesla_Model_3/0"
    assert {e.recording for e in events} == {"AstaZero/ASta_040719_platoon5"}
    assert first.n_samples == second.n_samples == N_ROWS and first.dt == 0.1 and first.t0 == T0
    np.testing.assert_allclose(first.gap, 21.0)  # IVS1: the gap in front of vehicle 2
    np.testing.assert_allclose(second.gap, 22.0)  # IVS2: the gap in front of vehicle 3
    np.testing.assert_allclose(first.v_leader, cols["Speed1"])
    np.testing.assert_allclose(first.v_follower, cols["Speed2"])
    np.testing.assert_allclose(second.v_leader, cols["Speed2"])
    np.testing.assert_allclose(second.v_follower, cols["Speed3"])
    assert np.isnan(first.a_follower).all() and math.isnan(first.leader_length)
    assert (first.leader_type, second.leader_type) == ("HV", "ACC")


def test_nan_stretch_splits_the_run(tmp_path):
    cols = platoon()
    cols["IVS2"][150:160] = np.nan  # 1 s without the gap in front of vehicle 3
    path = write(tmp_path / "a.csv", cols)
    events = load_unit(path, Criteria())
    # Pair 1-2 untouched; pair 2-3 keeps rows 0..149 (15 s), the 140 rows after the stretch are too few.
    assert [(e.leader_id[0], e.t0, e.n_samples) for e in events] == [("1", T0, 300), ("2", T0, 150)]
    filled = load_unit(path, Criteria(require_valid=False))
    assert [e.n_samples for e in filled] == [300, 300]
    np.testing.assert_allclose(filled[1].gap, 22.0)  # linear interpolation across the stretch
    assert [e.n_samples for e in load_unit(path, Criteria(require_valid=False), max_fill=0.5)] == [300, 150]


def test_speed_nan_breaks_both_pairs_of_that_vehicle(tmp_path):
    cols = platoon(400)
    cols["Speed2"][200] = np.nan
    events = load_unit(write(tmp_path / "a.csv", cols), Criteria())
    assert [(e.leader_id[0], e.n_samples, e.event_id.split("/")[-1]) for e in events] == [
        ("1", 200, "0"), ("1", 199, "201"), ("2", 200, "0"), ("2", 199, "201")]  # fmt: skip


def test_missing_time_step_and_gap_criterion_break_runs(tmp_path):
    cols = platoon(401)
    keep = np.ones(401, dtype=bool)
    keep[250] = False
    cols = {k: v[keep] for k, v in cols.items()}
    cols["IVS1"][:20] = 0.5
    events = load_unit(write(tmp_path / "a.csv", cols), Criteria(min_gap=1.0))
    assert [(e.leader_id[0], e.event_id.split("/")[-1], e.n_samples) for e in events] == [
        ("1", "20", 230), ("1", "251", 150), ("2", "0", 250), ("2", "251", 150)]  # fmt: skip


def test_leader_driver_change_starts_a_new_event(tmp_path):
    cols = platoon(400)
    cols["Driver1"][:200] = "ACC"
    events = load_unit(write(tmp_path / "a.csv", cols), Criteria())
    assert [(e.leader_id[0], e.leader_type, e.n_samples) for e in events] == [
        ("1", "ACC", 200), ("1", "HV", 200), ("2", "ACC", 400)]  # fmt: skip


def test_positions_in_lat_lon_and_no_metadata(tmp_path):
    cols = platoon(positions="LLA")
    events = load_unit(write(tmp_path / "JRC_run.csv", cols, metadata=[]), Criteria())
    assert [(e.follower_id, e.leader_id) for e in events] == [("2", "1"), ("3", "2")]
    kmh = {k: v * 0.75 * 3.6 if k.startswith("Speed") else v for k, v in cols.items()}
    with pytest.raises(DataError, match="not in m/s"):
        load_unit(write(tmp_path / "kmh.csv", kmh, metadata=[]), Criteria())


def test_vehicle_order_with_another_count_falls_back_to_positions(tmp_path):
    metadata = [*METADATA[:1], "Vehicle_order,Tesla Model 3,Audi A6,,,,", *METADATA[2:]]
    events = load_unit(write(tmp_path / "a.csv", platoon(), metadata), Criteria())
    assert [e.follower_id for e in events] == ["2", "3"]


def test_speeds_in_kmh_are_refused(tmp_path):
    cols = platoon()
    for i in (1, 2, 3):
        cols[f"Speed{i}"] = cols[f"Speed{i}"] * 0.75 * 3.6  # about 40-60 km/h: plausible numbers as m/s
    with pytest.raises(DataError, match="not in m/s") as info:
        load_unit(write(tmp_path / "a.csv", cols), Criteria())
    assert info.value.path == tmp_path / "a.csv"
    fast = platoon()
    fast["Speed1"] = fast["Speed1"] * 5.0  # 100 "m/s" and more
    with pytest.raises(DataError, match="Speed1 reaches"):
        load_unit(write(tmp_path / "b.csv", fast), Criteria())


def test_pairs_without_a_gap_column_are_left_out_and_no_pair_is_refused(tmp_path):
    cols = platoon()
    del cols["IVS2"]
    events = load_unit(write(tmp_path / "a.csv", cols), Criteria())
    assert [(e.follower_id, e.leader_id) for e in events] == [("2_Audi_A6", "1_Tesla_Model_3")]
    del cols["Speed2"]  # vehicles 1 and 3 are not consecutive: no pair at all
    with pytest.raises(DataError, match=r"no vehicle pair .* vehicles 1, 3, gap columns IVS1") as info:
        load_unit(write(tmp_path / "b.csv", cols), Criteria())
    assert info.value.path == tmp_path / "b.csv"
    no_speed = {k: v for k, v in platoon().items() if not k.startswith("Speed")}
    with pytest.raises(DataError, match="no Speed"):
        load_unit(write(tmp_path / "c.csv", no_speed), Criteria())


def test_nan_time_is_an_error_not_an_invalid_sample(tmp_path):
    cols = platoon()
    cols["Time"][10] = np.nan
    with pytest.raises(DataError, match="column Time has 1 NaN"):
        load_unit(write(tmp_path / "a.csv", cols), Criteria())
    cols = platoon()
    cols["Time"] = cols["Time"] + 0.03 * (np.arange(N_ROWS) % 2)
    with pytest.raises(DataError, match="0.1 s grid"):
        load_unit(write(tmp_path / "b.csv", cols), Criteria())


def test_blank_padding_rows_are_skipped(tmp_path):
    path = write(tmp_path / "a.csv", platoon())
    lines = path.read_text().splitlines()
    blank = "," * (lines[5].count(","))
    path.write_text("\n".join([*lines[:6], blank, blank, *lines[6:], blank]) + "\n")
    assert [e.n_samples for e in load_unit(path, Criteria())] == [N_ROWS, N_ROWS]


def test_truncated_non_numeric_and_headerless_files_are_refused(tmp_path):
    path = write(tmp_path / "a.csv", platoon())
    text = path.read_text()
    path.write_text(text[: len(text) - 60])
    with pytest.raises(DataError, match="cannot read"):
        load_unit(path, Criteria())
    path.write_text(text.replace("21.0,", "fast,", 1) if "21.0," in text else text.replace(",21.0", ",fast", 1))
    with pytest.raises(DataError, match="cannot read"):
        load_unit(path, Criteria())
    path.write_text("\n".join(METADATA) + "\n")
    with pytest.raises(DataError, match="no header line"):
        load_unit(path, Criteria())
    lines = text.splitlines()
    path.write_text("\n".join(lines[:6]) + "\n")
    with pytest.raises(DataError, match="no data rows"):
        load_unit(path, Criteria())


def test_fill_short_gaps_only_fills_bounded_stretches():
    x = np.array([np.nan, 1.0, np.nan, np.nan, 4.0, np.nan, np.nan, np.nan, 8.0, np.nan])
    frame = np.arange(10)
    np.testing.assert_array_equal(fill_short_gaps(x, frame, 2), [np.nan, 1, 2, 3, 4, np.nan, np.nan, np.nan, 8, np.nan])
    np.testing.assert_array_equal(fill_short_gaps(x, frame, 3), [np.nan, 1, 2, 3, 4, 5, 6, 7, 8, np.nan])
    skip = np.array([0, 1, 2, 3, 4, 6, 7, 8, 9, 10])  # a missing step inside the second stretch
    np.testing.assert_array_equal(fill_short_gaps(x, skip, 3), [np.nan, 1, 2, 3, 4, np.nan, np.nan, np.nan, 8, np.nan])


def test_discover_and_empty_directory(tmp_path):
    with pytest.raises(DataError, match="holds no OpenACC"):
        discover(tmp_path)
    write(tmp_path / "platoon2.csv", platoon(310))
    write(tmp_path / "platoon1.csv", platoon())
    (tmp_path / "notes.txt").write_text("Columns description: ...")
    assert [p.name for p in discover(tmp_path)] == ["notes.txt", "platoon1.csv", "platoon2.csv"]
    events = load_events("openacc", tmp_path, progress=False)
    folder = tmp_path.name
    assert [e.recording for e in events] == [f"{folder}/platoon{i}" for i in (1, 1, 2, 2)]


# --- the release as the JRC publishes it: campaign folders, side files, ZalaZone numbering --------------------

ZALA_NAMES = ["SKODA_TARGET", "MAZDA_3", "TOYOTA_RAV4", "AUDI_E_TRON", "BMW_I3", "MERCEDES_GLE450",
              "JAGUAR_I_PACE", "TESLA_MODELX", "TESLA_MODELS", "AUDI_A4"]  # fmt: skip
ZALA_LENGTHS = {"Mazda (3)": 4460, "Audi (e-tron)": 4901, "BMW (i3)": 4011, "Mercedes (GLE 450)": 4924,
                "Jaguar (I-Pace)": 4682, "Tesla (Model X)": 5037, "Tesla (Model S)": 4979}  # fmt: skip


def zalazone(n_rows: int = 400, acc: str = "") -> tuple[dict[str, np.ndarray], list[str]]:
    """A ZalaZone-style run: vehicles 2, 4..9 recorded (no 1, no 3), IVS4..IVS8, E/N and Lat/Lon in degrees,
    no Driver columns, time stamps that drift in their last digits, Vehicle_order longer than Number_of_vehicles."""
    full = platoon(n_rows, n=9)
    full["Time"] = 5370.0 + np.cumsum(np.full(n_rows, 0.1)) - 0.1  # 5370.299999999997 and the like
    cols: dict[str, np.ndarray] = {"Time": full["Time"]}
    lat0 = math.radians(46.88)
    for i in (2, 4, 5, 6, 7, 8, 9):
        east = full[f"E{i}"]
        cols[f"Speed{i}"], cols[f"E{i}"], cols[f"N{i}"] = full[f"Speed{i}"], east, full[f"N{i}"]
        cols[f"Lon{i}"] = 16.84 + np.degrees(east / (6_371_000.0 * math.cos(lat0)))
        cols[f"Lat{i}"] = np.full(n_rows, 46.88)
        cols[f"Alt{i}"] = np.full(n_rows, 227.0)
    for i in (4, 5, 6, 7, 8):
        cols[f"IVS{i}"] = full[f"IVS{i}"]
    metadata = ["Date,9,10,2019", "Vehicle_order," + ",".join(ZALA_NAMES) + ",", "Number_of_vehicles,8",
                f"ACC,{acc}", "Distance_setting,SL"]  # fmt: skip
    return cols, metadata


def release(root: Path) -> Path:
    """A release folder: two campaigns with runs, both namings of the specification sheet, notes and licences."""
    asta = root / "AstaZero"
    asta.mkdir(parents=True)
    write(asta / "ASta_040719_platoon5.csv", platoon())
    (asta / "AstaZero_veh_specifications.csv").write_text(
        "Vehicles,Length (mm),Top speed (km/h)\nTesla (Model 3),4694,225\nAudi (A6),4939,250\nBMW (X5),4922,243\n"
    )
    (asta / "AstaZero_notes.txt").write_text("Columns description: Time, Speed, IVS ...\n")
    (asta / "copyright.txt").write_text("(c) European Union\n")
    zala = root / "ZalaZone"
    zala.mkdir()
    cols, metadata = zalazone(acc="")
    for column in ("Speed6", "E6", "N6", "Lon6", "Lat6", "Alt6", "IVS5", "IVS6"):
        cols[column][150:155] = np.nan  # vehicle 6 without a fix: its cells are blank
    write(zala / "handling_part12.csv", cols, metadata)
    cols2, metadata2 = zalazone(acc="2")
    write(zala / "dynamic_part1.csv", cols2, metadata2)
    sheet = "".join(f"{name},{length},150\n" for name, length in ZALA_LENGTHS.items())
    (zala / "Veh_specifications.csv").write_text("Vehicles,Length (mm),Max power (kW)\n" + sheet)
    for name in ("README.md", "readme.txt", "README.pdf", "LICENSE"):
        (root / name).write_text("OpenACC\n")
    return root


def test_release_folder_extracts_every_pair_with_a_gap_column(tmp_path):
    root = release(tmp_path / "OpenACC")
    assert [p.relative_to(root).as_posix() for p in discover(root) if is_data_file(p)] == [
        "AstaZero/ASta_040719_platoon5.csv", "ZalaZone/dynamic_part1.csv", "ZalaZone/handling_part12.csv"]  # fmt: skip
    events = load_events("openacc", root, progress=False)
    pairs = sorted({(e.recording, e.follower_id, e.leader_id) for e in events})
    zala_pairs = [("5_BMW_I3", "4_AUDI_E_TRON"), ("6_MERCEDES_GLE450", "5_BMW_I3"),
                  ("7_JAGUAR_I_PACE", "6_MERCEDES_GLE450"), ("8_TESLA_MODELX", "7_JAGUAR_I_PACE"),
                  ("9_TESLA_MODELS", "8_TESLA_MODELX")]  # fmt: skip
    assert pairs == sorted(
        [
            ("AstaZero/ASta_040719_platoon5", "2_Audi_A6", "1_Tesla_Model_3"),
            ("AstaZero/ASta_040719_platoon5", "3_BMW_X5", "2_Audi_A6"),
        ]
        + [(f"ZalaZone/{run}", f, lead) for run in ("dynamic_part1", "handling_part12") for f, lead in zala_pairs]
    )
    handling = [e for e in events if e.recording == "ZalaZone/handling_part12"]
    # Blank cells of vehicle 6 break both of its pairs; the others run the whole file.
    assert [(e.leader_id[0], e.event_id.split("/")[-1], e.n_samples) for e in handling] == [
        ("4", "0", 400), ("5", "0", 150), ("5", "155", 245), ("6", "0", 150), ("6", "155", 245), ("7", "0", 400),
        ("8", "0", 400)]  # fmt: skip
    first = handling[0]
    assert first.t0 == 5370.0 and first.dt == 0.1 and "/positions/" not in first.event_id
    np.testing.assert_allclose(first.gap, 24.0)  # IVS4: the gap in front of vehicle 5
    assert (first.leader_length, first.follower_length) == (4.901, 4.011)  # from Veh_specifications.csv, mm
    asta = [e for e in events if e.recording == "AstaZero/ASta_040719_platoon5"]
    assert [(e.leader_length, e.follower_length) for e in asta] == [(4.694, 4.939), (4.939, 4.922)]
    np.testing.assert_allclose(first.v_follower, platoon(400, n=9)["Speed5"])


def test_spec_sheets_notes_and_licences_are_recognised(tmp_path):
    root = release(tmp_path / "OpenACC")
    kinds = {p.name: classify(p) for p in root.rglob("*") if p.is_file()}
    assert kinds == {
        "ASta_040719_platoon5.csv": "data", "handling_part12.csv": "data", "dynamic_part1.csv": "data",
        "AstaZero_veh_specifications.csv": "note: vehicle specification sheet",
        "Veh_specifications.csv": "note: vehicle specification sheet",
        "AstaZero_notes.txt": "note: documentation (README or campaign notes)",
        "README.md": "note: documentation (README or campaign notes)",
        "readme.txt": "note: documentation (README or campaign notes)",
        "README.pdf": "note: documentation (README or campaign notes)",
        "copyright.txt": "note: licence or copyright file", "LICENSE": "note: licence or copyright file",
    }  # fmt: skip
    assert is_data_file(root / "ZalaZone" / "handling_part12.csv")
    assert not is_data_file(root / "ZalaZone" / "Veh_specifications.csv")
    assert classify("results.parquet") == "note: not a CSV file"
    sheet = root / "AstaZero" / "AstaZero_veh_specifications.csv"
    with pytest.raises(DataError, match="vehicle specification sheet, not an OpenACC platoon run") as info:
        load_unit(sheet, Criteria())
    assert info.value.path == sheet
    only_sheets = tmp_path / "sheets"
    only_sheets.mkdir()
    (only_sheets / "Veh_specifications.csv").write_text("Vehicles,Length (mm)\nA,4000\n")
    with pytest.raises(DataError, match="no OpenACC platoon CSV files, only: vehicle specification sheet"):
        discover(only_sheets)


def test_positions_gap_option_reads_pairs_without_ivs_and_says_so(tmp_path):
    folder = tmp_path / "Casale"
    folder.mkdir()
    cols = platoon()
    del cols["IVS1"]  # vehicles 1 and 2 recorded, their gap column missing
    path = write(folder / "part3.csv", cols)
    with pytest.raises(DataError, match="needs vehicle lengths from a specification sheet") as info:
        load_unit(path, Criteria(), gap="positions")
    assert info.value.path == path
    (folder / "Veh_specifications.csv").write_text("Vehicles,Length (mm)\nTesla (Model 3),4694\nAudi (A6),4939\n")
    default = load_unit(path, Criteria())
    assert [(e.leader_id[0], "/positions/" in e.event_id) for e in default] == [("2", False)]
    events = load_unit(path, Criteria(), gap="positions")
    assert [(e.leader_id[0], "/positions/" in e.event_id) for e in events] == [("1", True), ("2", False)]
    by_positions, by_ivs = events
    assert by_positions.event_id == "openacc/Casale/part3/2_Audi_A6-1_Tesla_Model_3/positions/0"
    centre_distance = cols["E1"] - cols["E2"]  # same N: the vehicles drive east, vehicle 1 in front
    np.testing.assert_allclose(by_positions.gap, centre_distance - (4.694 + 4.939) / 2, rtol=1e-12)
    np.testing.assert_allclose(by_ivs.gap, 22.0)  # a pair with IVS keeps it; BMW X5 is not in the sheet
    assert math.isnan(by_ivs.follower_length) and by_ivs.leader_length == 4.939
    lla = platoon(positions="LLA")
    del lla["IVS1"]
    (by_lat_lon,) = [e for e in load_unit(write(folder / "part4.csv", lla), Criteria(), gap="positions")
                     if "/positions/" in e.event_id]  # fmt: skip
    np.testing.assert_allclose(by_lat_lon.gap, centre_distance - (4.694 + 4.939) / 2, atol=1e-3)
    with pytest.raises(DataError, match="option gap must be one of ivs, positions"):
        load_unit(path, Criteria(), gap="gnss")
    assert load_events("openacc", folder, progress=False, gap="positions")[0].event_id == by_positions.event_id


def test_positions_gap_leaves_out_vehicles_the_sheet_does_not_list(tmp_path):
    cols = platoon()
    del cols["IVS2"]
    path = write(tmp_path / "part1.csv", cols)
    (tmp_path / "Veh_specifications.csv").write_text("Vehicles,Length (mm)\nTesla (Model 3),4694\nAudi (A6),4939\n")
    events = load_unit(path, Criteria(), gap="positions")
    assert [e.leader_id[0] for e in events] == ["1"]  # pair 2-3 needs the BMW X5's length, which is missing


def test_read_lengths_units_and_orientations(tmp_path):
    sheet = tmp_path / "Veh_specifications.csv"
    sheet.write_text("Vehicles,Max power (kW),Length (m)\nRexton,133,4.85\nPanda,51,\n")
    assert read_lengths(sheet) == {"rexton": 4.85}
    sheet.write_text("Vehicle,Audi A8,Tesla Model 3\nLength,5302,4694\nWidth,1945,1849\n")  # transposed, no unit
    assert read_lengths(sheet) == {"audia8": 5.302, "teslamodel3": 4.694}
    sheet.write_text("Vehicles,Length (cm)\nAudi (A8),530.2\n")
    assert read_lengths(sheet) == {"audia8": pytest.approx(5.302)}
    sheet.write_text("Vehicles,Length (m)\nAudi (A8),5302\n")  # the label says metres, the value is in mm
    with pytest.raises(DataError, match="'Audi \\(A8\\)' is 5302.00 m long"):
        read_lengths(sheet)
    sheet.write_text("Vehicles,Max power (kW)\nRexton,133\n")
    with pytest.raises(DataError, match="no vehicle length column"):
        read_lengths(sheet)


def test_metadata_variants_acc_2_and_blank_and_a_longer_vehicle_order(tmp_path):
    cols, metadata = zalazone(300, acc="2")
    events = load_unit(write(tmp_path / "dynamic_part2.csv", cols, metadata), Criteria())
    assert [e.follower_id for e in events] == ["5_BMW_I3", "6_MERCEDES_GLE450", "7_JAGUAR_I_PACE",
                                               "8_TESLA_MODELX", "9_TESLA_MODELS"]  # fmt: skip
    blank_acc = [line if not line.startswith("ACC") else "ACC,,,,," for line in metadata]
    assert len(load_unit(write(tmp_path / "dynamic_part3.csv", cols, blank_acc), Criteria())) == 5
    short_order = [line if not line.startswith("Vehicle_order") else "Vehicle_order,A,B,C" for line in metadata]
    events = load_unit(write(tmp_path / "dynamic_part4.csv", cols, short_order), Criteria())
    assert events[0].follower_id == "5"  # fewer names than vehicles: numbers only


def test_damaged_files_are_refused_naming_the_file(tmp_path):
    cols = platoon()
    path = write(tmp_path / "a.csv", cols)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([*lines[:5], lines[5] + ",speed2", *[line + ",1.0" for line in lines[6:]]]) + "\n")
    with pytest.raises(DataError, match="column speed2 appears twice") as info:
        load_unit(path, Criteria())
    assert info.value.path == path
    blank = "," * lines[5].count(",")
    path.write_text("\n".join([*lines[:6], blank, blank]) + "\n")
    with pytest.raises(DataError, match="only empty data rows"):
        load_unit(path, Criteria())
    huge = platoon()
    huge["IVS1"][40] = 1e308
    with pytest.raises(DataError, match="gap 1e\\+308 m") as info:
        load_unit(write(tmp_path / "b.csv", huge), Criteria())
    assert info.value.path == tmp_path / "b.csv"
    path.write_bytes(b"\x00\xff\xfe garbage \x89PNG\r\n")
    with pytest.raises(DataError, match="no header line"):
        load_unit(path, Criteria())


def test_a_slightly_negative_speed_is_standstill_not_a_damaged_file(tmp_path):
    cols = platoon(400)
    cols["Speed3"][200] = -0.002  # cubic-spline undershoot at standstill
    cols["Speed2"][300] = -0.3  # Doppler noise at standstill
    events = load_unit(write(tmp_path / "a.csv", cols), Criteria())
    assert [(e.leader_id[0], e.n_samples) for e in events] == [("1", 400), ("2", 400)]
    first, second = events
    assert first.v_follower[300] == 0.0 and second.v_leader[300] == 0.0 and second.v_follower[200] == 0.0
    np.testing.assert_array_equal(np.delete(second.v_follower, 200), np.delete(cols["Speed3"], 200))


def test_a_speed_far_below_zero_or_a_column_of_the_other_sign_is_a_damaged_file(tmp_path):
    cols = platoon(400)
    cols["Speed2"][300] = -5.0
    with pytest.raises(DataError, match=r"a\.csv: column Speed2 has speed -5 m/s, below -1 m/s"):
        load_unit(write(tmp_path / "a.csv", cols), Criteria())
    cols = platoon(400)
    cols["Speed1"] = -cols["Speed1"]  # checked as recorded: not a store of 0 m/s
    with pytest.raises(DataError, match=r"b\.csv: column Speed1 has speed -2\d(\.\d+)? m/s, below -1 m/s"):
        load_unit(write(tmp_path / "b.csv", cols), Criteria())


# --- the findings on real release folders (issue 34): each file named with its real reason -------------------


def test_two_campaigns_with_the_same_file_names_stay_apart(tmp_path):
    for campaign, n_rows in (("Casale", N_ROWS), ("JRC_low_speed", N_ROWS + 10)):
        (tmp_path / campaign).mkdir()
        write(tmp_path / campaign / "part4.csv", platoon(n_rows))
    events = load_events("openacc", tmp_path, progress=False)
    assert [e.recording for e in events] == ["Casale/part4"] * 2 + ["JRC_low_speed/part4"] * 2
    assert len({e.event_id for e in events}) == 4
    assert events[2].event_id == "openacc/JRC_low_speed/part4/2_Audi_A6-1_Tesla_Model_3/0"


def test_an_empty_file_is_refused_as_empty(tmp_path):
    (tmp_path / "handling_part21.csv").write_bytes(b"")
    with pytest.raises(DataError, match=r"empty file \(0 bytes\)") as info:
        load_unit(tmp_path / "handling_part21.csv", Criteria())
    assert info.value.path == tmp_path / "handling_part21.csv"


def test_nul_padding_after_the_last_complete_row_is_cut_and_the_rows_before_read(tmp_path):
    path = write(tmp_path / "handling_part12.csv", platoon())
    text = path.read_bytes()
    cut = text.rfind(b"\n", 0, len(text) - 1) + 20  # inside the last row: that row is incomplete
    path.write_bytes(text[:cut] + b"\x00" * 4096)
    events = load_unit(path, Criteria())
    assert [e.n_samples for e in events] == [N_ROWS - 1, N_ROWS - 1]  # every complete row, the cut one left out
    np.testing.assert_allclose(events[0].v_follower, platoon()["Speed2"][: N_ROWS - 1])


def test_single_vehicle_files_have_no_leader(tmp_path):
    cols = platoon(n=1)
    with pytest.raises(DataError, match="no leader: only vehicle 1 is recorded"):
        load_unit(write(tmp_path / "solo.csv", cols), Criteria())
    single = {"Time": cols["Time"], "Speed": cols["Speed1"], "Lat": cols["E1"] * 0, "Lon": cols["E1"] * 0}
    with pytest.raises(DataError, match="no leader: a single-vehicle file"):
        load_unit(write(tmp_path / "single.csv", single), Criteria())


def test_the_lookup_table_is_metadata_and_every_side_file_is_listed(tmp_path):
    root = release(tmp_path / "OpenACC")
    table = root / "ZalaZone" / "Long_setting_vehs_in_mixed_timegap_experiment_handling.csv"
    table.write_text("filename,Long timegap setting\nhandling_part12,BMW_I3/MERCEDES_GLE450\n")
    (root / "ZalaZone" / "Zala_notes.txt").write_text("Columns description: ...\n")
    assert classify(table).startswith("note: metadata (lookup table")
    extraction = extract_events("openacc", root, progress=False, strict=True)  # the table stops nothing
    listed = {Path(s.file).name: (s.kind, s.reason) for s in extraction.skipped}
    assert listed[table.name] == ("not data", classify(table))
    assert listed["Zala_notes.txt"] == ("not data", "note: documentation (README or campaign notes)")
    assert listed["AstaZero_veh_specifications.csv"] == ("not data", "note: vehicle specification sheet")
    assert {"README.md", "readme.txt", "README.pdf", "LICENSE", "copyright.txt", "AstaZero_notes.txt"} <= set(listed)


def test_a_bad_option_value_is_one_error_before_any_file_is_read(tmp_path):
    for name in ("part1.csv", "part2.csv", "part3.csv"):
        write(tmp_path / name, platoon())
    with pytest.raises(DataError, match="option gap must be one of ivs, positions, got 'ipv'") as info:
        extract_events("openacc", tmp_path, progress=False, gap="ipv")
    assert str(tmp_path) not in str(info.value)  # about the option, not about a file
    with pytest.raises(DataError, match="option max_fill must be a number of seconds >= 0, got -1.0"):
        extract_events("openacc", tmp_path, progress=False, max_fill=-1.0)
    with pytest.raises(DataError, match="option gap must be one of"):
        load_unit(tmp_path / "part1.csv", Criteria(), gap="ipv")  # a direct call is checked too


def test_a_true_duplicate_is_set_aside_and_listed(tmp_path):
    for campaign in ("JRC_low_speed", "JRC_low_speed_copy"):
        (tmp_path / campaign).mkdir()
        write(tmp_path / campaign / "part5.csv", platoon())
    (tmp_path / "JRC_low_speed" / "part6.csv").write_bytes((tmp_path / "JRC_low_speed" / "part5.csv").read_bytes())
    write(tmp_path / "JRC_low_speed" / "part7.csv", platoon(310))  # the same size class, other bytes: kept
    for name in ("empty1.csv", "empty2.csv"):  # equal (empty) bytes, but each refused with its own reason
        (tmp_path / name).write_bytes(b"")
    extraction = extract_events("openacc", tmp_path, progress=False)
    assert sorted({e.recording for e in extraction.events}) == ["JRC_low_speed/part5", "JRC_low_speed/part7"]
    duplicates = [(Path(s.file).relative_to(tmp_path).as_posix(), s.reason) for s in extraction.skipped
                  if s.kind == "duplicate"]  # fmt: skip
    first = str(tmp_path / "JRC_low_speed" / "part5.csv")
    assert duplicates == [("JRC_low_speed/part6.csv", f"the same content as {first}"),
                          ("JRC_low_speed_copy/part5.csv", f"the same content as {first}")]  # fmt: skip
    assert [Path(s.file).name for s in extraction.problems] == ["empty1.csv", "empty2.csv"]
    assert "2 duplicate file(s) set aside" in extraction.summary()


def test_a_gap_jump_breaks_the_event(tmp_path):
    cols = platoon(400)
    cols["IVS1"][:200] = 91.0  # then 77, 63, 49, 35, 21 m within 0.5 s: more than speeds and positions allow
    cols["IVS1"][200:] = np.where(np.arange(200) < 5, 77.0 - 14.0 * np.arange(200), 21.0)
    cols["IVS2"][300:] += 1.5  # a step of 1.5 m that the positions do not make (the speeds would allow it)
    events = load_unit(write(tmp_path / "a.csv", cols), Criteria())
    # each step of the jump starts a run (the short ones are dropped), and so does the step of IVS2
    assert [(e.leader_id[0], e.event_id.split("/")[-1], e.n_samples) for e in events] == [
        ("1", "0", 200), ("1", "204", 196), ("2", "0", 300)]  # fmt: skip
    smooth = platoon(400)
    smooth["IVS1"] += 0.3 * np.sin(np.arange(400) / 7.0)  # gap noise within the tolerances: one event each
    assert [e.n_samples for e in load_unit(write(tmp_path / "b.csv", smooth), Criteria())] == [400, 400]


def test_meta_keeps_acc_distance_setting_from_the_lookup_table_and_the_make(tmp_path):
    root = release(tmp_path / "OpenACC")
    (root / "ZalaZone" / "Long_setting_vehs_in_mixed_timegap_experiment_handling.csv").write_text(
        "filename,Long timegap setting\nhandling_part5,BMW_I3\nhandling_part12,BMW_I3/MERCEDES_GLE450\n"
    )
    events = load_events("openacc", root, progress=False)
    handling = {e.follower_id: e.meta for e in events if e.recording == "ZalaZone/handling_part12"}
    assert handling["5_BMW_I3"] == {"distance_setting": "L", "follower_make": "BMW", "follower_vehicle": "BMW_I3"}
    assert handling["6_MERCEDES_GLE450"]["distance_setting"] == "L"
    assert {handling[f]["distance_setting"] for f in ("7_JAGUAR_I_PACE", "8_TESLA_MODELX")} == {"S"}
    dynamic = next(e.meta for e in events if e.recording == "ZalaZone/dynamic_part1")
    assert (dynamic["acc"], dynamic["distance_setting"]) == ("2", "SL")  # no row for it in the table: as written
    asta = next(e.meta for e in events if e.recording == "AstaZero/ASta_040719_platoon5")
    assert asta == {"acc": "1", "distance_setting": "SHORTEST", "follower_make": "Audi", "follower_vehicle": "Audi A6"}


def test_meta_round_trips_through_the_store_and_a_version_1_store_still_reads(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from editfollower.data import store

    events = load_unit(write(tmp_path / "a.csv", platoon()), Criteria())
    assert events[0].meta["follower_make"] == "Audi"
    path = store.write_events(tmp_path / "e.parquet", events)
    assert store.read_events(path) == events  # every field, meta included
    table = store.events_to_table(events).drop_columns(["meta"])
    stamp = dict(table.schema.metadata)
    stamp[b"editfollower.schema_version"] = b"1"
    pq.write_table(table.replace_schema_metadata(stamp), tmp_path / "v1.parquet")
    old = store.read_events(tmp_path / "v1.parquet")
    assert [e.meta for e in old] == [{}, {}]
    assert [(e.event_id, e.gap.tobytes()) for e in old] == [(e.event_id, e.gap.tobytes()) for e in events]
    bad = store.events_to_table(events).set_column(
        len(store.SCHEMA) - 1, pa.field("meta", pa.string(), nullable=False), pa.array(["[1]", "{}"])
    )
    pq.write_table(bad, tmp_path / "bad.parquet")
    with pytest.raises(DataError, match="meta cell is not a JSON object"):
        store.read_events(tmp_path / "bad.parquet")


def test_a_zipped_campaign_reads_as_its_folder_and_names_files_inside_the_archive(tmp_path):
    import zipfile

    root = release(tmp_path / "OpenACC")
    (root / "ZalaZone" / "handling_part21.csv").write_bytes(b"")
    archive = tmp_path / "ZalaZone.zip"
    with zipfile.ZipFile(archive, "w") as zipped:
        for path in sorted((root / "ZalaZone").iterdir()):
            zipped.write(path, f"ZalaZone/{path.name}")
    from_folder = extract_events("openacc", root / "ZalaZone", progress=False)
    from_zip = extract_events("openacc", archive, progress=False)
    assert from_zip.events == from_folder.events  # bit-identical, ids and recordings included
    assert {e.recording for e in from_zip.events} == {"ZalaZone/dynamic_part1", "ZalaZone/handling_part12"}
    named = {s.file: (s.kind, s.reason) for s in from_zip.skipped}
    empty = f"{archive}/ZalaZone/handling_part21.csv"
    assert named[empty] == ("data error", f"{empty}: empty file (0 bytes)")
    assert named[f"{archive}/ZalaZone/Veh_specifications.csv"][0] == "not data"
    (tmp_path / "broken.zip").write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(DataError, match="broken.zip: cannot read as a zip archive"):
        extract_events("openacc", tmp_path / "broken.zip", progress=False)


def test_a_campaign_folder_given_as_a_uri_gives_the_local_ids(tmp_path):
    campaign = tmp_path / "Casale"
    campaign.mkdir()
    write(campaign / "part4.csv", platoon())
    (campaign / "part5.csv").write_bytes(b"")
    local = extract_events("openacc", campaign, progress=False)
    remote = extract_events("openacc", campaign.as_uri(), progress=False)
    assert remote.events == local.events and {e.recording for e in remote.events} == {"Casale/part4"}
    assert [s.reason for s in remote.problems] == [f"{campaign.as_uri()}/part5.csv: empty file (0 bytes)"]
