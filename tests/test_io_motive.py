"""Motive CSV reader: the real samples in tests/data/motive, layout variants made from
them (what other Motive versions and spreadsheets write), and one test per kind of bad input."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motive_helpers import assert_same_take

from tipsense.errors import InputError
from tipsense.io.motive import apply_length_units, read_motive

TD = "timeanddoctor__parse_optitrack_csv__test.csv"  # Meters, 1 rigid body + rb markers + markers, CRLF
HA = "ha5dzs__optitrack-motive-file-converter__test_markers_enabled.csv"  # 18 markers, 360 Hz
NS = "neuma-script__pool-experiment__optitrack.csv"  # 5 rigid bodies, mm, LF
PH = "phausamann__rigid-body-motion__optitrack.csv"  # v1.22, no units/rotation rows, Euler, spreadsheet re-save
NS_DATA_LINE = 8  # first data row of the neuma file (1-based)


def text_of(samples, name) -> str:
    return (samples / name).read_bytes().decode("utf-8")


def rows_of(text: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(text)))


def write_rows(path, rows, *, quoting=csv.QUOTE_MINIMAL, newline="\n"):
    buf = io.StringIO()
    csv.writer(buf, quoting=quoting, lineterminator=newline).writerows(rows)
    path.write_text(buf.getvalue(), encoding="utf-8", newline="")
    return path


def write_text(path, text):
    path.write_bytes(text.encode("utf-8"))
    return path


# --- the real samples -------------------------------------------------------------------------


def test_every_sample_in_the_folder_reads(motive_samples):
    files = sorted(motive_samples.glob("*.csv"))
    assert {TD, HA, NS, PH} <= {f.name for f in files}
    for f in files:  # a newly copied real sample is read here before anyone writes its own test
        assert read_motive(f).meta["frames"] > 0, f.name


def test_every_v123_sample_reads_with_300_frames(motive_samples):
    for sample in (TD, HA, NS):  # the three 300-row excerpts; the v1.22 file has its own test
        take = read_motive(motive_samples / sample)
        assert take.meta["frames"] == 300
        assert take.meta["format_version"] == "1.23"
        for kind in ("rigid_bodies", "rigid_body_markers", "markers"):
            for name, df in getattr(take, kind).items():
                assert len(df) == 300, (sample, name)
                assert df["frame"].tolist() == list(range(300))
                np.testing.assert_allclose(df["t"], np.arange(300) / take.meta["export_rate_hz"])


def test_phausamann_v122_without_units_keeps_the_file_numbers(motive_samples):
    take = read_motive(motive_samples / PH)
    m = take.meta
    assert m["format_version"] == "1.22" and m["frames"] == 227 and m["total_exported_frames"] == 227
    assert (m["capture_rate_hz"], m["export_rate_hz"], m["total_frames_in_take"]) == (240.0, 60.0, 904)
    # No Length Units row: nothing is assumed, the numbers stay the file's own.
    assert m["length_units"] is None and m["position_units"] == "file"
    # No Rotation Type row, and rotations are X, Y, Z only: Euler angles, Motive's default order.
    assert (m["rotation_type"], m["rotation_type_assumed"]) == ("XYZ", True)
    assert list(take.rigid_bodies) == ["RigidBody 01", "RigidBody 02"]
    assert len(take.markers) == 11 and take.rigid_body_markers == {}
    one = take.body("RigidBody 01")
    np.testing.assert_allclose(one["t"], np.arange(227) / 60.0)
    np.testing.assert_allclose(one["t_file"].iloc[:4], [0, 0.016667, 0.033333, 0.05])
    # First data row: Rotation -5.911591, 29.923708, 2.317891 deg; Position -10.650912, 155.687256, -27.749178.
    np.testing.assert_allclose(one.loc[0, ["x", "y", "z"]].to_numpy(float), [-10.650912, 155.687256, -27.749178])
    q = Rotation.from_euler("XYZ", [-5.911591, 29.923708, 2.317891], degrees=True).as_quat()
    np.testing.assert_allclose(one.loc[0, ["qx", "qy", "qz", "qw"]].to_numpy(float), q, atol=1e-9)
    assert take.markers["Unlabeled 30390"]["x"].isna().sum() == 173
    assert np.isnan(take.markers["Unlabeled 30388"].loc[16, "x"])


def test_apply_length_units_scales_a_unitless_take(motive_samples):
    take = read_motive(motive_samples / PH)
    apply_length_units(take, "cm")
    assert take.meta["position_units"] == "mm" and take.meta["length_units_applied"] == "Centimeters"
    np.testing.assert_allclose(take.body("RigidBody 01").loc[0, "x"], -106.50912)
    np.testing.assert_allclose(take.markers["RigidBody 01:Marker1"].loc[0, "x"], -77.07328)
    with pytest.raises(ValueError, match="already in mm"):
        apply_length_units(take, "cm")


def test_unitless_absurd_check_judges_the_file_numbers(motive_samples, tmp_path):
    # Without units, 20000 may be 20 m in mm: read. Once the user says cm it is 200 m: refused.
    def edit(ls):
        _set_cell(NS_DATA_LINE + 3, 14, "20000.0")(ls)
        ls[0] = ls[0].replace(",Length Units,Millimeters", "")

    take = read_motive(bad(tmp_path, motive_samples, edit))
    assert take.meta["length_units"] is None
    with pytest.raises(InputError, match=r"bad\.csv:11: Right Forearm: position x = 200000\.0 mm is absurd .* units given as Centimeters"):
        apply_length_units(take, "cm")
    with pytest.raises(InputError, match=r"bad\.csv:11: Right Forearm: position x = 200000\.0 \(no Length Units; even as mm\) is absurd"):
        read_motive(bad(tmp_path, motive_samples, lambda ls: (edit(ls), _set_cell(NS_DATA_LINE + 3, 14, "200000.0")(ls))))


def test_timeanddoctor_meters_to_mm_and_frame4_gap(motive_samples):
    take = read_motive(motive_samples / TD)
    m = take.meta
    assert (m["export_rate_hz"], m["capture_rate_hz"], m["length_units"], m["rotation_type"]) == (120.0, 120.0, "Meters", "Quaternion")
    assert m["total_exported_frames"] == 499 and m["total_frames_in_take"] == 499
    assert m["capture_start_time"].startswith("2020-01-16 07.07.59.330")
    assert list(take.rigid_bodies) == ["ernesto_body"]
    assert list(take.rigid_body_markers) == [f"ernesto_body:Marker{i}" for i in range(1, 5)]
    assert list(take.markers) == [f"ernesto_body:Marker{i}" for i in range(1, 5)]
    body = take.body("ernesto_body")
    assert list(body.columns[:10]) == ["frame", "t", "t_file", "x", "y", "z", "qx", "qy", "qz", "qw"]
    # First row of the file: Position 3.717927, 0.045963, -2.209530 m; Mean Marker Error 0.000727 m.
    np.testing.assert_allclose(body.loc[0, ["x", "y", "z"]].to_numpy(float), [3717.927, 45.963, -2209.530])
    np.testing.assert_allclose(body.loc[0, "mean_marker_error"], 0.727)
    np.testing.assert_allclose(body.loc[0, ["qx", "qy", "qz", "qw"]].to_numpy(float), [-0.008570, -0.649345, -0.001615, -0.760444])
    # The gap: frame 4 has the rigid body and its rigid-body markers empty, the markers present.
    assert body["x"].isna().sum() == 1 and body["qw"].isna().sum() == 1 and np.isnan(body.loc[4, "x"])
    for name, df in take.rigid_body_markers.items():
        assert df["x"].isna().tolist() == [i == 4 for i in range(300)], name
        assert "marker_quality" in df and np.isnan(df.loc[4, "marker_quality"])
    for df in take.markers.values():
        assert df["x"].notna().all()
        assert 3000 < df["x"].iloc[0] < 4000  # mm


def test_ha5dzs_markers_only_last_three_empty(motive_samples):
    take = read_motive(motive_samples / HA)
    assert take.rigid_bodies == {} and take.rigid_body_markers == {}
    names = [f"Unlabeled {n}" for n in range(1036, 1054)]
    assert list(take.markers) == names
    untracked = {n: int(df["x"].isna().sum()) for n, df in take.markers.items()}
    assert untracked == {n: (300 if n in names[-3:] else 0) for n in names}
    assert take.meta["export_rate_hz"] == 360.0 and take.meta["length_units"] == "Millimeters"
    assert take.meta["capture_start_time"] == "2023-11-28 10.27.58.765 DU."
    assert take.meta["capture_start_frame"] == 78593
    # t comes from frame / rate, not from the ms-rounded Time column (kept as t_file).
    df = take.markers["Unlabeled 1036"]
    np.testing.assert_allclose(df["t"].iloc[:4], [0, 1 / 360, 2 / 360, 3 / 360])
    np.testing.assert_allclose(df["t_file"].iloc[:4], [0, 0.003, 0.006, 0.008])
    np.testing.assert_allclose(df.loc[0, ["x", "y", "z"]].to_numpy(float), [2659.741943, -830.793884, -2862.191650])


def test_neuma_five_rigid_bodies_with_spaces(motive_samples):
    take = read_motive(motive_samples / NS)
    assert list(take.rigid_bodies) == ["Right Hand", "Right Forearm", "Right Upper Arm", "Cue Stick", "Cue Ball 1"]
    assert take.markers == {} and take.rigid_body_markers == {}
    for df in take.rigid_bodies.values():
        assert df[["x", "y", "z", "qx", "qy", "qz", "qw"]].notna().all().all()
        assert "mean_marker_error" not in df
    hand = take.body("Right Hand")
    np.testing.assert_allclose(hand.loc[0, ["qx", "qy", "qz", "qw", "x", "y", "z"]].to_numpy(float),
                               [-0.408210, 0.563026, -0.715170, 0.069987, -563.813782, 442.488800, 992.204224])


def test_missing_rigid_body_lists_available(motive_samples):
    take = read_motive(motive_samples / NS)
    with pytest.raises(InputError, match="no rigid body named 'tip'.*'Right Hand'.*'Cue Ball 1'"):
        take.body("tip")


# --- layout variants --------------------------------------------------------------------------


def test_crlf_and_lf_and_bom_read_the_same(motive_samples, tmp_path):
    td = text_of(motive_samples, TD)
    assert "\r\n" in td
    lf = write_text(tmp_path / "lf.csv", td.replace("\r\n", "\n"))
    assert_same_take(read_motive(motive_samples / TD), read_motive(lf))
    ns = text_of(motive_samples, NS)
    crlf = write_text(tmp_path / "crlf.csv", "\ufeff" + ns.replace("\n", "\r\n"))
    assert_same_take(read_motive(motive_samples / NS), read_motive(crlf))


def test_spreadsheet_resave_quoted_padded_trailing_rows(motive_samples, tmp_path):
    rows = rows_of(text_of(motive_samples, TD).replace("\r\n", "\n"))
    width = max(len(r) for r in rows) + 2  # a spreadsheet pads to a rectangle, here wider still
    padded = [r + [""] * (width - len(r)) for r in rows] + [[""] * width] * 3
    f = write_rows(tmp_path / "resaved.csv", padded, quoting=csv.QUOTE_ALL, newline="\r\n")
    assert f.read_text().count('"') > 1000
    a, b = read_motive(motive_samples / TD), read_motive(f)
    assert b.meta["frames"] == 300
    assert_same_take(a, b)
    assert b.body("ernesto_body")["x"].isna().sum() == 1


def _neuma_to_euler(rows, order):
    """The neuma export as Motive writes it with Rotation Type = ``order`` (X, Y, Z in degrees)."""
    meta = rows[0][:]
    meta[meta.index("Rotation Type") + 1] = order
    head, data = rows[1:7], rows[7:]
    kind = head[4]
    keep = [j for j in range(len(kind)) if not (kind[j] == "Rotation" and head[5][j] == "W")]
    new_data = []
    for r in data:
        r = r[:]
        for j in range(len(kind)):
            if kind[j] == "Rotation" and head[5][j] == "X":
                q = [float(v) for v in r[j : j + 4]]
                ang = dict(zip(order, Rotation.from_quat(q).as_euler(order, degrees=True)))
                r[j : j + 3] = [f"{ang['X']:.6f}", f"{ang['Y']:.6f}", f"{ang['Z']:.6f}"]
        new_data.append([r[j] for j in keep])
    return [meta] + [[h[j] for j in keep] if len(h) > 1 else h for h in head] + new_data


@pytest.mark.parametrize("order", ["XYZ", "ZYX"])
def test_euler_rotation_becomes_quaternion(motive_samples, tmp_path, order):
    rows = rows_of(text_of(motive_samples, NS))
    f = write_rows(tmp_path / "euler.csv", _neuma_to_euler(rows, order))
    a, b = read_motive(motive_samples / NS), read_motive(f)
    assert b.meta["rotation_type"] == order
    for name in a.rigid_bodies:
        qa = a.rigid_bodies[name][["qx", "qy", "qz", "qw"]].to_numpy()
        qb = b.rigid_bodies[name][["qx", "qy", "qz", "qw"]].to_numpy()
        # q and -q are the same rotation; compare the rotation angle between them.
        angle = (Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude()
        assert np.degrees(angle).max() < 1e-3, name
        np.testing.assert_allclose(b.rigid_bodies[name]["x"], a.rigid_bodies[name]["x"])


def test_centimeters_to_mm(motive_samples, tmp_path):
    rows = rows_of(text_of(motive_samples, NS))
    rows[0][rows[0].index("Length Units") + 1] = "Centimeters"
    kind = rows[5]
    for r in rows[7:]:
        for j, k in enumerate(kind):
            if k == "Position":
                r[j] = f"{float(r[j]) / 10:.7f}"
    f = write_rows(tmp_path / "cm.csv", rows)
    a, b = read_motive(motive_samples / NS), read_motive(f)
    assert b.meta["length_units"] == "Centimeters"
    assert_same_take(a, b, atol=1e-5)


def test_old_unlabelled_header_rows(motive_samples, tmp_path):
    # Old exports: ",,Rigid Body,..." with no Type/Name/ID label in the first columns.
    rows = rows_of(text_of(motive_samples, NS))
    for i in (2, 3, 4):
        rows[i][1] = ""
    f = write_rows(tmp_path / "old.csv", rows)
    assert f.read_text().splitlines()[2].startswith(",,Rigid Body")
    assert_same_take(read_motive(motive_samples / NS), read_motive(f))


def test_parent_row(motive_samples, tmp_path):
    rows = rows_of(text_of(motive_samples, TD).replace("\r\n", "\n"))
    types = rows[2]
    parent = ["", "Parent"] + ["ernesto_body" if t == "Rigid Body Marker" else "" for t in types[2:]]
    rows.insert(5, parent)  # after the ID row, before the data kinds
    f = write_rows(tmp_path / "parent.csv", rows)
    b = read_motive(f)
    assert_same_take(read_motive(motive_samples / TD), b)
    assert b.meta["parents"]["ernesto_body:Marker1"] == "ernesto_body"


def test_timecode_column(motive_samples, tmp_path):
    rows = rows_of(text_of(motive_samples, NS))
    for i, r in enumerate(rows):
        if i in (2, 3, 4, 5):
            r.insert(2, "")
        elif i == 6:
            r.insert(2, "TimeCode")
        elif i >= 7:
            fr = int(r[0])
            r.insert(2, f"00:00:{fr // 120:02d}:{fr % 120 // 4:02d}.{fr % 4}")
    f = write_rows(tmp_path / "tc.csv", rows)
    b = read_motive(f)
    assert_same_take(read_motive(motive_samples / NS), b)
    assert b.meta["has_timecode"] and b.timecode.iloc[5] == "00:00:00:01.1"


def test_capture_rate_differs_from_export_rate(motive_samples, tmp_path):
    rows = rows_of(text_of(motive_samples, NS))
    rows[0][rows[0].index("Capture Frame Rate") + 1] = "240.000000"
    f = write_rows(tmp_path / "rates.csv", rows)
    b = read_motive(f)
    assert (b.meta["capture_rate_hz"], b.meta["export_rate_hz"]) == (240.0, 120.0)
    np.testing.assert_allclose(b.body("Cue Stick")["t"], np.arange(300) / 120.0)
    # An export whose Frame column keeps capture frame numbers (0, 2, 4, ... at 240 Hz capture).
    for r in rows[7:]:
        r[0] = str(2 * int(r[0]))
    b = read_motive(write_rows(tmp_path / "rates2.csv", rows))
    np.testing.assert_allclose(b.body("Cue Stick")["t"], np.arange(300) / 120.0)


def test_long_take_reads(motive_samples, tmp_path):
    # 60 Hz x 10 min = 36000 rows must read in well under a second (timed in benchmarks/).
    rows = rows_of(text_of(motive_samples, NS))
    data = rows[7:]
    big = [[str(i), f"{i / 120:.6f}"] + data[i % 300][2:] for i in range(36000)]
    f = write_rows(tmp_path / "long.csv", rows[:7] + big)
    take = read_motive(f)
    assert take.meta["frames"] == 36000 and take.body("Right Hand")["frame"].iloc[-1] == 35999


# --- bad input --------------------------------------------------------------------------------


def bad(tmp_path, samples, edit, name=NS):
    lines = text_of(samples, name).splitlines()
    edit(lines)
    return write_text(tmp_path / "bad.csv", "\n".join(lines) + "\n")


def test_not_a_motive_export(tmp_path):
    f = write_text(tmp_path / "x.csv", "t,goal_deg,present_deg\n0,1,2\n")
    with pytest.raises(InputError, match=r"x\.csv:1: not a Motive CSV export"):
        read_motive(f)


def test_empty_file_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="empty file"):
        read_motive(write_text(tmp_path / "e.csv", ""))
    with pytest.raises(InputError, match="cannot read"):
        read_motive(tmp_path / "nope.csv")


def test_header_only(motive_samples, tmp_path):
    f = bad(tmp_path, motive_samples, lambda ls: ls.__delitem__(slice(7, None)))
    with pytest.raises(InputError, match=r"bad\.csv:7: header only"):
        read_motive(f)


def test_non_monotonic_frames(motive_samples, tmp_path):
    def swap(ls):
        ls[20], ls[21] = ls[21], ls[20]

    with pytest.raises(InputError, match=r"bad\.csv:22:1: frame numbers not increasing \(14 then 13\)"):
        read_motive(bad(tmp_path, motive_samples, swap))


def test_time_going_backwards(motive_samples, tmp_path):
    def back(ls):
        cells = ls[30].split(",")
        cells[1] = "0.001"
        ls[30] = ",".join(cells)

    with pytest.raises(InputError, match=r"bad\.csv:31:2: time goes backwards"):
        read_motive(bad(tmp_path, motive_samples, back))


def _set_cell(line_no, col, value):
    def edit(ls):
        cells = ls[line_no - 1].split(",")
        cells[col - 1] = value
        ls[line_no - 1] = ",".join(cells)

    return edit


def test_non_numeric_cell(motive_samples, tmp_path):
    f = bad(tmp_path, motive_samples, _set_cell(50, 7, "12;5"))
    with pytest.raises(InputError, match=r"bad\.csv:50:7: non-numeric value '12;5' in column 'Right Hand Position X'"):
        read_motive(f)


@pytest.mark.parametrize("text", ["nan", "NaN", "inf", "-inf"])
def test_nan_and_inf_text(motive_samples, tmp_path, text):
    f = bad(tmp_path, motive_samples, _set_cell(40, 10, text))
    with pytest.raises(InputError, match=r"bad\.csv:40:10: .*(non-numeric|infinite)"):
        read_motive(f)


@pytest.mark.parametrize("text", ["inf", "12.5"])
def test_a_frame_number_that_is_not_a_whole_number(motive_samples, tmp_path, text):
    f = bad(tmp_path, motive_samples, _set_cell(40, 1, text))
    with pytest.raises(InputError, match=rf"bad\.csv:40:1: frame number {float(text)!r} is not an integer"):
        read_motive(f)


def test_absurd_position(motive_samples, tmp_path):
    f = bad(tmp_path, motive_samples, _set_cell(60, 7, "250000.0"))  # 250 m
    with pytest.raises(InputError, match=r"bad\.csv:60: Right Hand: position x .* absurd"):
        read_motive(f)


def test_absurd_position_in_meters(motive_samples, tmp_path):
    def edit(ls):
        _set_cell(NS_DATA_LINE + 3, 14, "150.0")(ls)  # Right Forearm x in m after the unit change
        ls[0] = ls[0].replace("Length Units,Millimeters", "Length Units,Meters")

    with pytest.raises(InputError, match=r"bad\.csv:\d+: Right \w+: position .* absurd"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_quaternion_norm_far_from_one(motive_samples, tmp_path):
    f = bad(tmp_path, motive_samples, _set_cell(70, 6, "0.9"))  # Right Hand qw
    with pytest.raises(InputError, match=r"bad\.csv:70: Right Hand: quaternion norm .* far from 1"):
        read_motive(f)


def test_row_with_too_few_cells(motive_samples, tmp_path):
    def edit(ls):
        ls[99] = ls[99].rsplit(",", 1)[0]

    with pytest.raises(InputError, match=r"bad\.csv:100: row has 36 cells, the header defines 37"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_row_with_too_many_cells(motive_samples, tmp_path):
    def edit(ls):
        ls[120] = ls[120] + ",1.0"

    with pytest.raises(InputError, match=r"bad\.csv:121: row has 38 cells, the header defines 37"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_a_quote_left_open_in_a_row_names_its_line(motive_samples, tmp_path):
    # An unpaired quote would run its cell on to the end of the file (the csv module then gives up
    # at its field size limit, or counts one row where there are hundreds).
    def edit(ls):
        ls[7] = ls[7].replace(",", ',"', 1)

    with pytest.raises(InputError, match=r"bad\.csv:8: a quote opens a cell that does not end on its row"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_empty_row_inside_data(motive_samples, tmp_path):
    def edit(ls):
        ls[150] = ""

    with pytest.raises(InputError, match=r"bad\.csv:151: "):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_unknown_units(motive_samples, tmp_path):
    def edit(ls):
        ls[0] = ls[0].replace("Length Units,Millimeters", "Length Units,Furlongs")

    with pytest.raises(InputError, match=r"bad\.csv:1: unknown Length Units 'Furlongs'"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_header_that_lost_a_position_column(motive_samples, tmp_path):
    # Found by tests/test_fuzz_readers.py: a blank Type cell drops the column from its body, which
    # then had no x and failed later (KeyError) in inspect and prepare.
    def edit(ls):
        cells = ls[2].split(",")
        cells[6] = ""  # Right Hand, Position X
        ls[2] = ",".join(cells)

    with pytest.raises(InputError, match=r"bad\.csv:7:3: Rigid Body 'Right Hand' has no Position X column"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_quaternion_export_without_w(motive_samples, tmp_path):
    def edit(ls):  # the metadata still says Quaternion
        for i in range(2, len(ls)):
            cells = ls[i].split(",")
            del cells[5]  # Right Hand, Rotation W
            ls[i] = ",".join(cells)

    with pytest.raises(InputError, match=r"bad\.csv:7:3: Rotation Type is Quaternion but the rotation has no W column"):
        read_motive(bad(tmp_path, motive_samples, edit))


def test_input_never_modified(motive_samples):
    before = (motive_samples / TD).read_bytes()
    read_motive(motive_samples / TD)
    assert (motive_samples / TD).read_bytes() == before
