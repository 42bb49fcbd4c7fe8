"""Unit tests of the musculoskeletal-stage readers (TRC, C3D, STO/MOT, ExternalLoads) and signals."""
import warnings

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms import motion_io as mio
from kneeflow.ms import signal as sig

RATE = 100.0


def _write_trc(path, names, positions, units="mm", rate=RATE, t0=0.0, trailing_tab=True,
               blanks=(), zeros=()):
    """A TRC file in the Vicon/OpenSim layout; positions (n, m, 3) in ``units``."""
    n, m, _ = positions.shape
    end = "\t" if trailing_tab else ""
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{rate:g}\t{rate:g}\t{n}\t{m}\t{units}\t{rate:g}\t1\t{n}",
             "Frame#\tTime\t" + "".join(f"{name}\t\t\t" for name in names),
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(m)) + end,
             ""]
    for i in range(n):
        cells = [str(i + 1), f"{t0 + i / rate:.6f}"]
        for j in range(m):
            for k in range(3):
                if (i, j) in blanks:
                    cells.append("")
                elif (i, j) in zeros:
                    cells.append("0")
                else:
                    cells.append(repr(float(positions[i, j, k])))
        lines.append("\t".join(cells) + end)
    path.write_text("\n".join(lines) + "\n")
    return path


def _positions(n=40, m=3, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    base = rng.uniform(-1.0, 1.0, size=(1, m, 3))
    return base + 0.1 * np.sin(2 * np.pi * t)[:, None, None] * np.arange(1, m + 1)[None, :, None]


# ------------------------------------------------------------------------------------------ TRC

@pytest.mark.parametrize("units,scale", [("mm", 1e-3), ("m", 1.0)])
def test_trc_round_trip(tmp_path, units, scale):
    pos_m = _positions()
    names = ["RASI", "LASI", "R.Knee"]
    path = _write_trc(tmp_path / "trial.trc", names, pos_m / scale, units=units, t0=0.5)
    traj = mio.read_trc(path)
    assert traj.names == names
    assert traj.rate_hz == RATE
    assert traj.units_in_file == units
    assert traj.positions_m.shape == (40, 3, 3)
    np.testing.assert_allclose(traj.positions_m, pos_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.time_s, 0.5 + np.arange(40) / RATE, atol=1e-9)
    np.testing.assert_allclose(traj.marker("R.Knee"), pos_m[:, 2])
    assert traj.all_zero_markers == []


def test_trc_blank_cells_missing_trailing_columns_and_zero_frames(tmp_path):
    pos = _positions()
    path = _write_trc(tmp_path / "t.trc", ["A", "B", "C"], pos * 1000, trailing_tab=False,
                      blanks={(5, 1)}, zeros={(7, 0), (8, 0)})
    lines = path.read_text().splitlines()
    cells = lines[6 + 10].split("\t")  # data row 11: drop marker C entirely (short row)
    lines[6 + 10] = "\t".join(cells[:-3])
    path.write_text("\n".join(lines) + "\n")
    traj = mio.read_trc(path)
    valid = traj.valid()
    assert not valid[5, 1] and not valid[7, 0] and not valid[8, 0] and not valid[10, 2]
    assert valid.sum() == 40 * 3 - 4
    assert np.isnan(traj.positions_m[5, 1]).all()


def test_trc_all_zero_marker_warns_and_is_nan(tmp_path):
    pos = _positions()
    pos[:, 1] = 0.0
    path = _write_trc(tmp_path / "t.trc", ["A", "Dead", "C"], pos * 1000)
    with pytest.warns(UserWarning, match="Dead"):
        traj = mio.read_trc(path)
    assert traj.all_zero_markers == ["Dead"]
    assert np.isnan(traj.marker("Dead")).all()
    assert np.isfinite(traj.marker("A")).all()


def test_trc_windows_nan_spelling_is_missing(tmp_path):
    pos = _positions()
    path = _write_trc(tmp_path / "t.trc", ["A", "B", "C"], pos * 1000)
    lines = path.read_text().splitlines()
    cells = lines[6].split("\t")
    cells[2:5] = ["-nan(ind)", "nan", "1.#QNAN"]
    lines[6] = "\t".join(cells)
    path.write_text("\n".join(lines) + "\n")
    traj = mio.read_trc(path)
    assert np.isnan(traj.positions_m[0, 0]).all() and np.isfinite(traj.positions_m[1, 0]).all()


def test_trc_rounded_time_column_is_regularised(tmp_path):
    pos = _positions(n=30)
    path = _write_trc(tmp_path / "t.trc", ["A", "B", "C"], pos * 1000, rate=120.0, t0=0.44)
    lines = path.read_text().splitlines()
    for i in range(6, len(lines)):
        cells = lines[i].split("\t")
        cells[1] = f"{float(cells[1]):.3f}"  # 1 ms resolution, as the DM treadmill files
        lines[i] = "\t".join(cells)
    path.write_text("\n".join(lines) + "\n")
    traj = mio.read_trc(path)
    np.testing.assert_allclose(traj.time_s, 0.44 + np.arange(30) / 120.0, atol=1e-12)
    assert 0 < traj.header["time_regularized_max_shift_s"] < 0.5 / 120
    raw = mio.read_trc(path, uniform_time=False)
    assert set(np.round(np.diff(raw.time_s), 6)) == {0.008, 0.009}

    # dropped frames: Frame# jumps and Time follows it
    lines = path.read_text().splitlines()
    del lines[10:12]
    path.write_text("\n".join(lines) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NumFrames disagrees with the rows
        traj = mio.read_trc(path)
    expected = 0.44 + np.r_[0:4, 6:30] / 120.0
    np.testing.assert_allclose(traj.time_s, expected, atol=1e-12)

    # a Time column that does not match DataRate is kept, with a warning
    path = _write_trc(tmp_path / "u.trc", ["A", "B", "C"], pos * 1000, rate=100.0)
    text = path.read_text().replace("100\t100\t30", "50\t50\t30", 1)
    path.write_text(text)
    with pytest.warns(UserWarning, match="Time column departs from DataRate=50"):
        traj = mio.read_trc(path)
    np.testing.assert_allclose(traj.time_s, np.arange(30) / 100.0, atol=1e-9)


def test_trc_coordinates_in_the_wrong_unit_are_named(tmp_path):
    """Units m over millimetre data (coordinates of hundreds of metres), and Units mm over metre
    data (four markers within a millimetre): the Units field and the likely unit are named."""
    pos = _positions(m=4)                                          # metres, spread ~1 m
    path = _write_trc(tmp_path / "m.trc", ["A", "B", "C", "D"], pos * 1000, units="m")
    with pytest.raises(InputError, match=r"m\.trc: Units: expected the unit .* up to \d+ m: are they in millimetres"):
        mio.read_trc(path)
    path = _write_trc(tmp_path / "mm.trc", ["A", "B", "C", "D"], pos, units="mm")
    with pytest.raises(InputError, match=r"mm\.trc: Units: expected the unit .* are they in metres"):
        mio.read_trc(path)
    assert mio.read_trc(_write_trc(tmp_path / "ok.trc", ["A", "B", "C", "D"], pos * 1000, units="mm")).positions_m.shape


def test_a_truncated_trc_is_an_error(tmp_path):
    """A file that ends inside a row, short of its NumFrames, is truncated (was a warning, and the
    stage went on with the frames it had)."""
    pos = _positions(m=4)
    path = _write_trc(tmp_path / "t.trc", ["A", "B", "C", "D"], pos * 1000)
    text = path.read_text()
    path.write_text(text[: text.rindex("\n", 0, len(text) // 2) + 25])       # stop inside a row mid-file
    with pytest.raises(InputError, match=r"t\.trc: data: expected NumFrames=40 complete rows .*truncated"):
        mio.read_trc(path)


def test_trc_bad_inputs_name_file_and_field(tmp_path):
    pos = _positions()
    path = _write_trc(tmp_path / "t.trc", ["A", "B", "C"], pos, units="inches")
    with pytest.raises(InputError, match=r"t\.trc: Units: expected mm, cm or m"):
        mio.read_trc(path)
    path = _write_trc(tmp_path / "u.trc", ["A", "B", "C"], pos * 1000)
    text = path.read_text().replace("\t-", "\tabc", 1)
    path.write_text(text)
    with pytest.raises(InputError, match=r"u\.trc: line \d+ marker \w \w: expected a number"):
        mio.read_trc(path)
    with pytest.raises(InputError, match="no such file"):
        mio.read_trc(tmp_path / "absent.trc")
    traj = mio.read_trc(_write_trc(tmp_path / "v.trc", ["A", "B", "C"], pos * 1000))
    with pytest.raises(InputError, match="marker 'Z'"):
        traj.marker("Z")


# ------------------------------------------------------------------------------------------ C3D

def test_c3d_written_with_ezc3d_reads_back(tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    n, m = 60, 3
    t = np.arange(n) / RATE
    truth_m = np.zeros((n, m, 3))
    truth_m[:, 0] = np.c_[t, 0.1 + 0 * t, 0.2 + 0 * t]
    truth_m[:, 1] = np.c_[0.5 + 0 * t, np.sin(t), 0.7 + 0 * t]
    points = np.ones((4, m, n))
    points[:3] = np.transpose(truth_m, (2, 1, 0)) * 1000.0  # mm; marker C stays at 0,0,0
    residuals = np.zeros((1, m, n))
    residuals[0, 1, 10:15] = -1.0
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [RATE]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ("A", "B", "C")
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c3d["data"]["points"] = points
    c3d["data"]["meta_points"] = {"residuals": residuals, "camera_masks": np.zeros((7, m, n), dtype=bool)}
    c3d.write(str(tmp_path / "trial.c3d"))

    with pytest.warns(UserWarning, match=r"\(NaN\): C$"):
        traj = mio.read_c3d(tmp_path / "trial.c3d")
    assert traj.names == ["A", "B", "C"]
    assert traj.rate_hz == RATE and traj.units_in_file == "mm"
    np.testing.assert_allclose(traj.time_s, t)
    np.testing.assert_allclose(traj.marker("A"), truth_m[:, 0], atol=1e-6)
    b = traj.marker("B")
    assert np.isnan(b[10:15]).all() and np.isfinite(b[:10]).all() and np.isfinite(b[15:]).all()
    np.testing.assert_allclose(b[15:], truth_m[15:, 1], atol=1e-6)
    assert traj.all_zero_markers == ["C"]

    analogs = np.vstack([np.sin(np.arange(2 * n) / 7.0), np.arange(2 * n, dtype=float)])[None]
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [RATE]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ("A",)
    c3d["data"]["points"] = points[:, :1, :]
    c3d["parameters"]["ANALOG"]["RATE"]["value"] = [2 * RATE]
    c3d["parameters"]["ANALOG"]["LABELS"]["value"] = ("Fz1", "Fx1")
    c3d["data"]["analogs"] = analogs
    c3d.write(str(tmp_path / "analog.c3d"))
    storage = mio.read_c3d_analogs(tmp_path / "analog.c3d")
    assert storage.columns == ["Fz1", "Fx1"]
    np.testing.assert_allclose(storage.values, analogs[0].T, atol=1e-5)
    np.testing.assert_allclose(storage.time_s, np.arange(2 * n) / (2 * RATE))


def test_c3d_bad_file(tmp_path):
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d file at all")
    with pytest.raises(InputError, match=r"bad\.c3d"):
        mio.read_c3d(bad)


# -------------------------------------------------------------------------------------- Storage

V1_MOT = """Coordinates
version=1
nRows=3
nColumns=3
inDegrees=yes

Units are S.I. units (second, meters, Newtons, ...)
Angles are in degrees.

endheader
time	knee_angle_r	pelvis_tx
0.00	10.0	0.5
0.01	20.0	0.6
0.02	30.0	0.7
"""

V3_STO = """DataType=double
version=3
OpenSimVersion=4.3
endheader
time\thip_flexion_r\t
0\t0.1\t
0.5\t0.2\t
"""

SPACED_MOT = """walk_grf.mot
version=3
nRows 2
nColumns  3
inDegrees=no
endheader
      time   ground_force_vy   ground_force_px
  0.00000000   100.0   0.1
  0.00050000   200.0   0.2
"""


def test_storage_headers_and_in_degrees(tmp_path):
    (tmp_path / "a.mot").write_text(V1_MOT)
    a = mio.read_storage(tmp_path / "a.mot")
    assert a.in_degrees is True and a.name == "Coordinates"
    assert a.columns == ["knee_angle_r", "pelvis_tx"]
    np.testing.assert_allclose(a.column("knee_angle_r"), [10, 20, 30])
    rad = a.to_radians(["knee_angle_r"])
    assert rad.in_degrees is False
    np.testing.assert_allclose(rad.column("knee_angle_r"), np.deg2rad([10, 20, 30]))
    np.testing.assert_allclose(rad.column("pelvis_tx"), [0.5, 0.6, 0.7])
    np.testing.assert_allclose(a.column("knee_angle_r"), [10, 20, 30])  # original untouched
    with pytest.raises(InputError, match="column 'nope'"):
        a.to_radians(["nope"])

    (tmp_path / "b.sto").write_text(V3_STO)
    b = mio.read_storage(tmp_path / "b.sto")
    assert b.in_degrees is False and b.columns == ["hip_flexion_r"] and b.name == "b"
    np.testing.assert_allclose(b.to_radians(["hip_flexion_r"]).values, b.values)  # not in degrees

    (tmp_path / "c.mot").write_text(SPACED_MOT)
    c = mio.read_storage(tmp_path / "c.mot")
    assert c.columns == ["ground_force_vy", "ground_force_px"] and c.header["nRows"] == "2"
    np.testing.assert_allclose(c.time_s, [0, 0.0005])


def test_storage_bad_header_and_row_count_warning(tmp_path):
    (tmp_path / "a.sto").write_text("time\tx\n0\t1\n")
    with pytest.raises(InputError, match="endheader"):
        mio.read_storage(tmp_path / "a.sto")
    (tmp_path / "b.sto").write_text(V1_MOT.replace("inDegrees=yes", "inDegrees=maybe"))
    with pytest.raises(InputError, match="inDegrees: expected yes or no"):
        mio.read_storage(tmp_path / "b.sto")
    (tmp_path / "c.sto").write_text(V1_MOT.replace("nRows=3", "nRows=5"))
    with pytest.warns(UserWarning, match="nRows=5"):
        mio.read_storage(tmp_path / "c.sto")
    (tmp_path / "e.sto").write_text("endheader\ntime\tx\n")
    with pytest.raises(InputError, match="data: expected at least one data row"):
        mio.read_storage(tmp_path / "e.sto")
    (tmp_path / "d.sto").write_text(V1_MOT.replace("0.01\t20.0\t0.6", "0.01\t20.0"))
    with pytest.raises(InputError, match=r"line \d+: expected 3 values"):
        mio.read_storage(tmp_path / "d.sto")


@pytest.mark.parametrize("bad", ["nan", "inf", "-Infinity"])
def test_storage_nan_or_inf_names_column_and_row(tmp_path, bad):
    (tmp_path / "a.mot").write_text(V1_MOT.replace("0.01\t20.0\t0.6", f"0.01\t20.0\t{bad}"))
    with pytest.raises(InputError, match=r"column pelvis_tx: expected finite.*data row 2.*time 0\.01"):
        mio.read_storage(tmp_path / "a.mot")
    (tmp_path / "b.mot").write_text(V1_MOT.replace("0.01\t20.0\t0.6", "0.01\t20.0\tx1"))
    with pytest.raises(InputError, match="column pelvis_tx: expected numbers"):
        mio.read_storage(tmp_path / "b.mot")


def test_write_storage_round_trip_and_atomic(tmp_path):
    rng = np.random.default_rng(3)
    time_s = np.arange(50) / 120.0
    values = rng.normal(size=(50, 4)) * [1, 1e-7, 1e5, 3]
    columns = ["knee_flex_r", "knee_tx_r", "ground_force_vy", "hip_add_r"]
    path = mio.write_storage(tmp_path / "out" / "ik.mot", time_s, columns, values, in_degrees=True,
                             name="ik")
    assert sorted(p.name for p in path.parent.iterdir()) == ["ik.mot"]  # no temporary left behind
    back = mio.read_storage(path)
    assert back.columns == columns and back.in_degrees is True and back.name == "ik"
    np.testing.assert_array_equal(back.time_s, time_s)
    np.testing.assert_array_equal(back.values, values)
    text = path.read_text().splitlines()
    assert text[:6] == ["ik", "version=1", "nRows=50", "nColumns=5", "inDegrees=yes", "endheader"]
    with pytest.raises(ValueError, match="non-finite"):
        mio.write_storage(tmp_path / "bad.sto", time_s, columns, values * np.nan)
    assert not (tmp_path / "bad.sto").exists()


# ------------------------------------------------------------------------------- External loads

EXTERNAL_LOADS_40000 = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
  <ExternalLoads name="externalloads">
    <objects>
      <ExternalForce name="right">
        <applied_to_body>calcn_r</applied_to_body>
        <force_expressed_in_body>ground</force_expressed_in_body>
        <point_expressed_in_body>ground</point_expressed_in_body>
        <force_identifier>ground_force_v</force_identifier>
        <point_identifier>ground_force_p</point_identifier>
        <torque_identifier>ground_torque_</torque_identifier>
      </ExternalForce>
      <ExternalForce name="left">
        <applied_to_body>{left_body}</applied_to_body>
        <force_expressed_in_body>ground</force_expressed_in_body>
        <point_expressed_in_body>ground</point_expressed_in_body>
        <force_identifier>l_ground_force_v</force_identifier>
        <point_identifier>l_ground_force_p</point_identifier>
        <torque_identifier>l_ground_torque_</torque_identifier>
      </ExternalForce>
    </objects>
    <groups />
    <datafile>walk_grf.mot</datafile>
  </ExternalLoads>
</OpenSimDocument>
"""

EXTERNAL_LOADS_30000 = """<?xml version="1.0" encoding="UTF-8"?>
<OpenSimDocument Version="30000">
  <ExternalLoads name="externalloads">
    <defaults/>
    <objects>
      <ExternalForce name="Right_GRF">
        <isDisabled>false</isDisabled>
        <applied_to_body>calcn_r</applied_to_body>
        <force_expressed_in_body>ground</force_expressed_in_body>
        <point_expressed_in_body>ground</point_expressed_in_body>
        <force_identifier>ground_force_v</force_identifier>
        <point_identifier>ground_force_p</point_identifier>
        <torque_identifier>ground_torque_</torque_identifier>
        <data_source_name>Unassigned</data_source_name>
      </ExternalForce>
      <ExternalForce name="Hand">
        <isDisabled>true</isDisabled>
        <applied_to_body>hand_r</applied_to_body>
        <force_identifier>hand_force_v</force_identifier>
        <data_source_name>hand.mot</data_source_name>
      </ExternalForce>
    </objects>
    <groups/>
    <datafile>/abs/subject01_walk1_grf.mot</datafile>
    <external_loads_model_kinematics_file>ik.mot</external_loads_model_kinematics_file>
    <lowpass_cutoff_frequency_for_load_kinematics>6</lowpass_cutoff_frequency_for_load_kinematics>
  </ExternalLoads>
</OpenSimDocument>
"""


def _grf_storage(n=11):
    time_s = np.arange(n) / 1000.0
    columns, values = [], []
    for prefix, fy in (("", 700.0), ("l_", 300.0)):
        for name, col in ((f"{prefix}ground_force_v", (1.0, fy, -2.0)),
                          (f"{prefix}ground_force_p", (0.3, 0.0, 0.2)),
                          (f"{prefix}ground_torque_", (0.0, 1.5, 0.0))):
            for axis, value in zip("xyz", col):
                columns.append(name + axis)
                values.append(np.full(n, value) + time_s)
    return mio.Storage(time_s=time_s, columns=columns, values=np.array(values).T, source="walk_grf.mot")


def test_external_loads_40000_and_ground_reactions(tmp_path):
    path = tmp_path / "walk_external_loads.xml"
    path.write_text(EXTERNAL_LOADS_40000.format(left_body="calcn_l"))
    forces, datafile = mio.read_external_loads(path, known_bodies={"calcn_r", "calcn_l", "tibia_r"})
    assert [f.name for f in forces] == ["right", "left"]
    assert forces[1].applied_to_body == "calcn_l" and forces[0].torque_identifier == "ground_torque_"
    assert forces[0].columns()["force"] == ["ground_force_vx", "ground_force_vy", "ground_force_vz"]
    assert datafile == tmp_path / "walk_grf.mot"
    grf = mio.ground_reactions(_grf_storage(), forces)
    force, point, torque = grf["left"]
    assert force.shape == point.shape == torque.shape == (11, 3)
    np.testing.assert_allclose(force[0], [1.0, 300.0, -2.0])
    np.testing.assert_allclose(point[0], [0.3, 0.0, 0.2])
    np.testing.assert_allclose(torque[0], [0.0, 1.5, 0.0])


def test_external_loads_unknown_body_names_body_force_file(tmp_path):
    path = tmp_path / "loads.xml"
    path.write_text(EXTERNAL_LOADS_40000.format(left_body="foot_l"))
    with pytest.raises(InputError) as info:
        mio.read_external_loads(path, known_bodies={"calcn_r", "calcn_l"})
    message = str(info.value)
    assert "loads.xml" in message and "'left'" in message and "foot_l" in message
    forces, _ = mio.read_external_loads(path)  # no body list: accepted as written
    assert forces[1].applied_to_body == "foot_l"


def test_external_loads_30000(tmp_path):
    path = tmp_path / "old.xml"
    path.write_text(EXTERNAL_LOADS_30000)
    forces, datafile = mio.read_external_loads(path, known_bodies={"calcn_r", "hand_r"})
    assert [f.name for f in forces] == ["Right_GRF", "Hand"]
    assert forces[0].enabled and forces[0].data_source is None
    assert not forces[1].enabled and forces[1].data_source == "hand.mot"
    assert forces[1].point_identifier is None and forces[1].force_expressed_in_body == "ground"
    assert str(datafile) == "/abs/subject01_walk1_grf.mot"


def test_external_loads_bad_xml_and_missing_columns(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<OpenSimDocument><ExternalLoads>")
    with pytest.raises(InputError, match=r"bad\.xml: XML"):
        mio.read_external_loads(bad)
    other = tmp_path / "model.xml"
    other.write_text("<OpenSimDocument><Model/></OpenSimDocument>")
    with pytest.raises(InputError, match="ExternalLoads"):
        mio.read_external_loads(other)
    path = tmp_path / "loads.xml"
    path.write_text(EXTERNAL_LOADS_40000.format(left_body="calcn_l"))
    forces, _ = mio.read_external_loads(path)
    storage = _grf_storage()
    keep = [i for i, c in enumerate(storage.columns) if c != "l_ground_force_pz"]
    storage = mio.Storage(storage.time_s, [storage.columns[i] for i in keep], storage.values[:, keep],
                          source="walk_grf.mot")
    with pytest.raises(InputError, match=r"walk_grf\.mot: column l_ground_force_pz.*'left'"):
        mio.ground_reactions(storage, forces)


def test_ground_reactions_refuse_millimetre_points():
    storage = _grf_storage()
    storage.values[:, storage.index("ground_force_px")] = 300.0  # mm written where m expected
    forces = [mio.ExternalForce("right", "calcn_r", force_identifier="ground_force_v",
                                point_identifier="ground_force_p")]
    with pytest.raises(InputError, match="millimetres"):
        mio.ground_reactions(storage, forces)
    storage.header["Units"] = "mm"  # ... unless the header says so
    force, point, torque = mio.ground_reactions(storage, forces)["right"]
    np.testing.assert_allclose(point[:, 0], 0.3)
    np.testing.assert_array_equal(torque, 0.0)


def test_time_coverage():
    markers = np.arange(0.75, 3.0, 1 / 120)
    mio.check_time_coverage(markers, np.arange(0.750833, 3.1, 1 / 1200), "grf.sto")  # 1 sample late: ok
    with pytest.raises(InputError) as info:
        mio.check_time_coverage(markers, np.arange(1.0, 3.1, 1 / 1200), "grf.sto")
    message = str(info.value)
    assert "grf.sto: time" in message and "0.75-2.99" in message and "found 1-3.099" in message
    with pytest.raises(InputError, match="found 0.75-2.5"):
        mio.check_time_coverage(markers, np.arange(0.75, 2.5 + 1e-9, 1 / 1200), "grf.sto")


# --------------------------------------------------------------------------------------- Signal

def _cubic_trajectories(n=101, gaps=((20, 26), (60, 62))):
    t = np.linspace(0.0, 1.0, n)
    rate = (n - 1) / 1.0
    polys = [(0.1, -0.2, 0.3, 0.05), (1.0, 0.0, -0.5, 0.2), (-0.3, 0.4, 0.0, -0.1)]
    truth = np.zeros((n, 2, 3))
    for k, (a, b, c, d) in enumerate(polys):
        truth[:, 0, k] = a + b * t + c * t ** 2 + d * t ** 3
        truth[:, 1, k] = 0.5 + 0.1 * k + 0 * t
    pos = truth.copy()
    for start, stop in gaps:
        pos[start:stop, 0] = np.nan
    pos[:3, 1] = np.nan  # leading: not captured, not a gap
    pos[-2:, 1] = np.nan
    traj = mio.MarkerTrajectories(time_s=t, names=["M1", "M2"], positions_m=pos, rate_hz=rate,
                                  source="synthetic.trc")
    return traj, truth


def test_find_gaps_excludes_edges():
    traj, _ = _cubic_trajectories()
    assert sig.find_gaps(traj.positions_m) == {0: [(20, 26), (60, 62)]}
    dead = np.full((10, 1, 3), np.nan)
    assert sig.find_gaps(dead) == {}


def test_fill_gaps_exact_on_cubic():
    traj, truth = _cubic_trajectories()
    filled, report = sig.fill_gaps(traj, max_gap_s=0.1)
    np.testing.assert_allclose(filled.positions_m[:, 0], truth[:, 0], atol=1e-12)
    assert np.isnan(filled.positions_m[:3, 1]).all() and np.isnan(filled.positions_m[-2:, 1]).all()
    assert [(g["marker"], g["start"], g["stop"], g["n_frames"]) for g in report["filled"]] == \
        [("M1", 20, 26, 6), ("M1", 60, 62, 2)]
    assert report["filled"][0]["duration_s"] == pytest.approx(0.06)
    assert report["not_captured"] == {"M2": {"leading_frames": 3, "trailing_frames": 2}}
    assert np.isnan(traj.positions_m[20, 0]).all()  # input untouched


def test_fill_gaps_long_gap_names_marker():
    traj, _ = _cubic_trajectories(gaps=((20, 40),))
    with pytest.raises(InputError) as info:
        sig.fill_gaps(traj, max_gap_s=0.1)
    message = str(info.value)
    assert "synthetic.trc" in message and "marker M1" in message and "frames 20-39" in message
    assert "0.2 s" in message
    filled, report = sig.fill_gaps(traj, max_gap_s=0.1, names=["M2"])  # M1 not asked for
    assert report["filled"] == []


def test_butterworth_passband_stopband_zero_lag():
    rate, cutoff = 200.0, 6.0
    t = np.arange(0.0, 10.0, 1.0 / rate)
    core = slice(200, -200)

    def fit(y, f):
        basis = np.c_[np.sin(2 * np.pi * f * t[core]), np.cos(2 * np.pi * f * t[core])]
        a, b = np.linalg.lstsq(basis, y[core], rcond=None)[0]
        return np.hypot(a, b), np.arctan2(b, a)

    slow = sig.butterworth_lowpass(np.sin(2 * np.pi * 1.0 * t), rate, cutoff)
    amplitude, phase = fit(slow, 1.0)
    assert abs(amplitude - 1.0) < 0.005
    assert abs(phase) < 1e-6  # zero lag
    assert np.argmax(np.correlate(slow, np.sin(2 * np.pi * t), "full")) - (len(t) - 1) == 0
    fast = sig.butterworth_lowpass(np.sin(2 * np.pi * 40.0 * t), rate, cutoff)
    assert fit(fast, 40.0)[0] < 0.01
    assert np.abs(fast[core]).max() < 0.01
    # gain at the cutoff: 0.5 as designed (forward-backward), 1/sqrt(2) with the correction
    at_cut = sig.butterworth_lowpass(np.sin(2 * np.pi * cutoff * t), rate, cutoff)
    assert fit(at_cut, cutoff)[0] == pytest.approx(0.5, abs=1e-3)
    corrected, report = sig.butterworth_lowpass(np.sin(2 * np.pi * cutoff * t), rate, cutoff,
                                                correct_cutoff=True, return_report=True)
    assert fit(corrected, cutoff)[0] == pytest.approx(2 ** -0.5, abs=1e-3)
    assert report["effective_order"] == 8 and report["design_cutoff_hz"] > cutoff


def test_butterworth_nan_runs_and_axis():
    rate = 200.0
    t = np.arange(0.0, 5.0, 1.0 / rate)
    x = np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)])  # (2, n): filter along axis 1
    x[0, 300:320] = np.nan
    x[1, 990:] = np.nan
    x[1, 980:990] = 1.0  # a 10-sample island, shorter than the padding (15)
    x[1, 970:980] = np.nan
    with pytest.warns(UserWarning, match="unfiltered"):
        y, report = sig.butterworth_lowpass(x, rate, 6.0, axis=1, return_report=True)
    assert y.shape == x.shape
    np.testing.assert_array_equal(np.isnan(y), np.isnan(x))
    assert report["unfiltered_runs"] == [{"series": (1,), "start": 980, "stop": 990}]
    np.testing.assert_array_equal(y[1, 980:990], 1.0)
    clean = sig.butterworth_lowpass(np.sin(2 * np.pi * t), rate, 6.0)
    np.testing.assert_allclose(y[0, 400:900], clean[400:900], atol=1e-3)


def test_butterworth_cutoff_above_nyquist():
    with pytest.raises(InputError, match="Nyquist"):
        sig.butterworth_lowpass(np.zeros(100), 100.0, 50.0)
    with pytest.raises(InputError, match="cutoff_hz"):
        sig.butterworth_lowpass(np.zeros(100), 100.0, -1.0)


def test_lowpass_markers_keeps_names():
    traj, _ = _cubic_trajectories(gaps=())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        filtered, report = sig.lowpass_markers(traj, cutoff_hz=6.0)
    assert filtered.names == traj.names and report["unfiltered_runs"] == []
    np.testing.assert_array_equal(np.isnan(filtered.positions_m), np.isnan(traj.positions_m))
