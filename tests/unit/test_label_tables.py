"""Label-name tables as users export them from 3D Slicer, ITK-SNAP or a spreadsheet."""
import pytest

from kneeflow.errors import InputError
from kneeflow.segment.labels import canonical_structure_name, read_label_table


def test_tsv_table(tmp_path):
    path = tmp_path / "labels.tsv"
    path.write_text("value\tname\n1\tFemur\n2\tTibia\n5\tFemoral component\n")
    assert read_label_table(path) == {1: "Femur", 2: "Tibia", 5: "Femoral component"}


def test_itksnap_label_file(tmp_path):
    path = tmp_path / "labels.txt"
    path.write_text(
        "################################################\n"
        "# ITK-SnAP Label Description File\n"
        "#    IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL\n"
        "    0     0    0    0        0  0  0    \"Clear Label\"\n"
        "    1   255    0    0        1  1  1    \"Femur\"\n"
        "    2     0  255    0        1  1  1    \"Tibial tray\"\n")
    assert read_label_table(path) == {1: "Femur", 2: "Tibial tray"}


def test_slicer_colour_table(tmp_path):
    path = tmp_path / "labels.ctbl"
    path.write_text("# Color table file labels.ctbl\n# 3 values\n0 Background 0 0 0 0\n"
                    "3 patella 128 174 128 255\n4 fibula 241 214 145 255\n")
    assert read_label_table(path) == {3: "patella", 4: "fibula"}


@pytest.mark.parametrize("raw, expected", [
    ("Femur", "femur"), ("right_tibia", "tibia"), ("Patellar button", "patellar_component"),
    ("tibial-tray", "tibial_tray"), ("Femoral Component", "femoral_component"), ("Menisci", None)])
def test_structure_names(raw, expected):
    assert canonical_structure_name(raw) == expected


def test_bad_row_is_named(tmp_path):
    path = tmp_path / "labels.tsv"
    path.write_text("value\tname\n1\tFemur\nfemur\t2\n")
    with pytest.raises(InputError, match=r"line 3: expected an integer label value then a name"):
        read_label_table(path)


def test_missing_table(tmp_path):
    with pytest.raises(InputError, match=r"no such file"):
        read_label_table(tmp_path / "nope.tsv")
