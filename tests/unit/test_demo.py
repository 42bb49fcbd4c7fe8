"""The demo subject generator: closed, non-overlapping, adult-sized, deterministic geometry and CT."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from kneeflow.demo import (BONES, COMPONENTS, DemoKneeParameters, build_demo_knee, generate_demo_subject)
from kneeflow.demo import generate as demo_generate
from kneeflow.demo.anatomy import min_gap
from kneeflow.errors import InputError

MM = 1e-3
CT_KW = dict(spacing_m=1.5e-3, supersample=2, noise_hu=20.0, psf_sigma_m=0.6e-3)


@pytest.fixture(scope="module")
def knee():
    return build_demo_knee(seed=0)


@pytest.fixture(scope="module")
def knee_again():
    return build_demo_knee(seed=0)


@pytest.fixture(scope="module")
def knee_other():
    return build_demo_knee(seed=1)


@pytest.fixture(scope="module")
def subject_dirs(tmp_path_factory, knee):
    """The same small CT subject written twice (seed 0); the second over an existing trials/."""
    first = tmp_path_factory.mktemp("demo_a") / "demo"
    second = tmp_path_factory.mktemp("demo_b") / "demo"
    (second / "trials").mkdir(parents=True)
    (second / "trials" / "keep.txt").write_text("added by a later stage\n")
    summary = generate_demo_subject(first, seed=0, **CT_KW)
    generate_demo_subject(second, seed=0, **CT_KW)
    return first, second, summary


def _all_meshes(k):
    return {**{f"bone:{n}": m for n, m in k.bones.items()}, **{f"cad:{n}": m for n, m in k.cad.items()},
            **{f"placed:{n}": m for n, m in k.placed_components().items()}}


def _intersection_volume(a, b) -> float:
    result = trimesh.boolean.intersection([a, b], engine="manifold", check_volume=False)
    return 0.0 if len(result.faces) == 0 else abs(float(result.volume))


# ----------------------------------------------------------------------------------------------
# geometry

@pytest.fixture(params=["knee", "knee_other"])
def any_knee(request):
    return request.getfixturevalue(request.param)


def test_meshes_closed_single_and_positive(any_knee):
    knee = any_knee
    for name, mesh in _all_meshes(knee).items():
        assert mesh.is_watertight, name
        assert mesh.is_winding_consistent, name
        assert mesh.volume > 0, name
        assert mesh.body_count == 1, name
        # survives STL (float32) + reader vertex welding
        reread = trimesh.Trimesh(mesh.vertices.astype(np.float32), mesh.faces, process=True)
        assert reread.is_watertight, name
    for mesh, material in knee.envelope:
        assert mesh.is_watertight and mesh.volume > 0, material
    assert knee.info["femoral_component_slivers_dropped"] == 0


def test_bones_do_not_overlap(any_knee):
    knee = any_knee
    names = list(BONES)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert _intersection_volume(knee.bones[a], knee.bones[b]) < 1e-9, (a, b)  # < 1 mm^3


def test_stated_gaps(any_knee):
    knee = any_knee
    b, c = knee.bones, knee.placed_components()
    p = knee.params
    assert min_gap(b["femur"], b["tibia"]) > 10 * MM            # through the implant
    assert min_gap(b["femur"], b["patella"]) > 1 * MM
    assert min_gap(b["fibula"], b["femur"]) > 20 * MM
    assert min_gap(b["tibia"], b["fibula"]) == pytest.approx(p.fibula_tibia_gap_m, abs=0.05 * MM)
    assert min_gap(c["femoral_component"], c["tibial_insert"]) == pytest.approx(p.tibiofemoral_gap_m,
                                                                              abs=0.1 * MM)
    assert min_gap(c["femoral_component"], c["patellar_button"]) == pytest.approx(p.patellofemoral_gap_m,
                                                                                abs=0.05 * MM)
    assert min_gap(c["femoral_component"], c["tibial_tray"]) > 5 * MM
    assert min_gap(c["tibial_insert"], b["femur"]) > 1 * MM
    assert min_gap(b["patella"], c["femoral_component"]) > 1 * MM
    assert min_gap(c["tibial_tray"], b["fibula"]) > 1 * MM
    # implants sit on, not in, their bones
    assert _intersection_volume(c["femoral_component"], b["femur"]) < 1e-9
    assert _intersection_volume(c["tibial_tray"], b["tibia"]) < 1e-9
    assert _intersection_volume(c["patellar_button"], b["patella"]) < 1e-9
    assert _intersection_volume(c["tibial_insert"], c["tibial_tray"]) < 1e-9


def test_bones_inside_leg_envelope(any_knee):
    knee = any_knee
    p = knee.params
    inner_x = p.leg_half_width_m - p.fat_thickness_m
    inner_y = p.leg_half_depth_m - p.fat_thickness_m
    for name, mesh in {**knee.bones, **knee.placed_components()}.items():
        v = mesh.vertices
        r = ((v[:, 0] - p.leg_centre_x_m) / inner_x) ** 2 + ((v[:, 1] - p.leg_centre_y_m) / inner_y) ** 2
        assert r.max() < 0.95, name


def test_poses_map_cad_to_world(knee):
    for name in COMPONENTS:
        pose = knee.poses[name]
        rot = pose[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-12) and np.linalg.det(rot) > 0
        assert np.allclose(pose[3], [0, 0, 0, 1])
        angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
        assert 0.3 < angle < 12.0, name                   # seeded, a few degrees, not identity
        expected = knee.cad[name].vertices @ rot.T + pose[:3, 3]
        np.testing.assert_allclose(knee.placed(name).vertices, expected, atol=1e-12)
        assert np.array_equal(knee.placed(name).faces, knee.cad[name].faces)
    np.testing.assert_array_equal(knee.poses["tibial_insert"], knee.poses["tibial_tray"])
    # tray frame: z is the cut normal with the posterior slope (tilted towards -y)
    z_axis = knee.poses["tibial_tray"][:3, 2]
    slope = np.degrees(np.arctan2(-z_axis[1], z_axis[2]))
    assert 2.0 < slope < 8.0


def test_cad_frames_and_component_shapes(knee):
    p = knee.params
    fc = knee.cad["femoral_component"].bounds
    # origin at the centre of the distal cut: the distal surface ~ one resection depth below it
    assert fc[0][2] == pytest.approx(-p.femoral_distal_resection_m, abs=1.5 * MM)
    assert fc[0][0] < 0 < fc[1][0] and fc[0][1] < 0 < fc[1][1]
    assert 65 * MM < fc[1][0] - fc[0][0] < 90 * MM           # ML width of the component
    assert 50 * MM < fc[1][1] - fc[0][1] < 75 * MM           # AP size
    assert 2e-5 < knee.cad["femoral_component"].volume < 6e-5  # a shell, ~20-60 cm^3
    # open between the condyles posteriorly: no metal on the midline behind the distal cut centre
    comp = knee.cad["femoral_component"]
    probe = trimesh.creation.box(extents=[6 * MM, 15 * MM, 30 * MM])
    probe.apply_translation([0.0, fc[0][1] + 7.5 * MM, 5 * MM])
    assert _intersection_volume(comp, probe) < 1e-9
    # the resected femur lies on the kept side of the five cuts (below the cut height)
    inv = np.linalg.inv(knee.poses["femoral_component"])
    femur_cad = knee.bones["femur"].vertices @ inv[:3, :3].T + inv[:3, 3]
    low = femur_cad[femur_cad[:, 2] < p.femoral_cut_height_m - 1 * MM]
    planes = knee.info["femoral_cut_planes_cad"]
    assert set(planes) == {"distal", "anterior", "posterior", "anterior_chamfer", "posterior_chamfer"}
    for name, plane in planes.items():
        assert np.max(low @ plane["normal"]) < plane["offset_m"] + 2e-6, name
        assert np.max(low @ plane["normal"]) > plane["offset_m"] - 0.5 * MM, name   # the cut is bone
    tray = knee.cad["tibial_tray"].bounds
    assert tray[0][2] == pytest.approx(-p.stem_length_m, abs=0.5 * MM)   # stem into the tibia
    assert tray[1][2] == pytest.approx(p.tray_thickness_m, abs=0.05 * MM)
    insert = knee.cad["tibial_insert"].bounds
    assert insert[0][2] == pytest.approx(p.tray_thickness_m, abs=1e-6)    # sits on the tray
    assert 8 * MM < insert[1][2] - insert[0][2] < 14 * MM
    button = knee.cad["patellar_button"].bounds
    assert button[1][0] - button[0][0] == pytest.approx(p.button_diameter_m, abs=0.3 * MM)
    assert -button[0][1] == pytest.approx(p.button_height_m, abs=0.1 * MM)  # dome towards -y
    assert knee.materials == {"femoral_component": "metal", "tibial_tray": "metal",
                              "tibial_insert": "polyethylene", "patellar_button": "polyethylene"}


def test_adult_dimensions(knee):
    femur, tibia, patella, fibula = (knee.bones[n] for n in BONES)
    fb = femur.bounds
    assert 70 * MM < fb[1][0] - fb[0][0] < 95 * MM          # epicondylar width
    # the femur with its component restores the native distal femur
    native = np.vstack([femur.vertices, knee.placed("femoral_component").vertices])
    assert 55 * MM < np.ptp(native[:, 1]) < 75 * MM          # AP of the lateral condyle and trochlea
    assert abs(native[:, 2].min()) < 1.5 * MM                # distal condyles at the joint line
    assert fb[1][2] > 150 * MM                               # femur covers 150 mm above the joint
    tb = tibia.bounds
    assert tb[0][2] < -150 * MM and tb[1][2] < -5 * MM
    assert 65 * MM < tb[1][0] - tb[0][0] < 90 * MM           # plateau ML (at the cut)
    assert 45 * MM < tb[1][1] - tb[0][1] < 65 * MM           # plateau AP
    pe = patella.extents
    assert 38 * MM < pe[0] < 52 * MM and 38 * MM < pe[2] < 56 * MM and 10 * MM < pe[1] < 18 * MM
    v = fibula.vertices
    head = v[v[:, 2] > fibula.bounds[1][2] - 20 * MM]
    assert 18 * MM < np.ptp(head[:, 0]) < 32 * MM            # fibular head ~25 mm
    assert fibula.bounds[0][2] < -150 * MM
    assert -20 * MM < fibula.bounds[1][2] < -10 * MM        # head ~10-15 mm below the plateau
    shaft = femur.section(plane_origin=[0, 0, 150 * MM], plane_normal=[0, 0, 1]).vertices
    assert 24 * MM < np.ptp(shaft[:, 1]) < 33 * MM           # femoral shaft diameter (AP)
    shaft = tibia.section(plane_origin=[0, 0, -150 * MM], plane_normal=[0, 0, 1]).vertices
    assert 21 * MM < np.ptp(shaft[:, 0]) < 30 * MM           # tibial shaft diameter


def test_determinism(knee, knee_again, knee_other):
    for name, mesh in _all_meshes(knee).items():
        other = _all_meshes(knee_again)[name]
        assert np.array_equal(mesh.vertices, other.vertices), name
        assert np.array_equal(mesh.faces, other.faces), name
    for name in COMPONENTS:
        assert np.array_equal(knee.poses[name], knee_again.poses[name])
    assert not np.allclose(knee.poses["femoral_component"], knee_other.poses["femoral_component"])
    assert knee.bones["femur"].vertices.shape != knee_other.bones["femur"].vertices.shape or not \
        np.allclose(knee.bones["femur"].vertices, knee_other.bones["femur"].vertices)
    assert knee.params != knee_other.params
    assert knee.nominal_params == knee_other.nominal_params == DemoKneeParameters()


def test_parameters_round_trip_and_validation(knee):
    values = knee.params.to_dict()
    assert DemoKneeParameters.from_dict(json.loads(json.dumps(values))) == knee.params
    with pytest.raises(InputError, match="unknown"):
        DemoKneeParameters.from_dict({**values, "condyle_radius": 0.02})
    with pytest.raises(InputError, match="millimetres"):
        DemoKneeParameters(condyle_radius_medial_m=22.0)
    with pytest.raises(InputError, match="finite"):
        DemoKneeParameters(tibial_slope_deg=float("nan"))


def test_ct_paint_order(knee):
    materials = [m for _, m in knee.ct_structures()]
    assert materials == ["fat", "soft_tissue", "bone", "bone", "bone", "bone",
                         "polyethylene", "polyethylene", "metal", "metal"]


def test_bad_arguments():
    with pytest.raises(InputError, match="seed"):
        build_demo_knee(seed=-1)
    with pytest.raises(InputError, match="params"):
        build_demo_knee(params={"condyle_radius_medial_m": 0.02})
    with pytest.raises(InputError, match="spacing_m"):
        generate_demo_subject("/nonexistent/never", spacing_m=0.5)


# ----------------------------------------------------------------------------------------------
# the subject folder and the CT

def test_subject_folder(subject_dirs):
    out, second, summary = subject_dirs
    for name in COMPONENTS:
        assert (out / "cad" / f"{name}.stl").is_file()
        assert (out / "truth" / f"{name}.stl").is_file()
    for name in BONES:
        assert (out / "truth" / f"{name}.stl").is_file()
    subject = json.loads((out / "subject.json").read_text())
    assert subject["id"] == "demo" and subject["side"] == "right"
    assert subject["mass_kg"] == 75.0 and subject["height_m"] == 1.75
    assert subject["image"] == "ct.nii.gz"
    assert subject["cad"] == {n: f"cad/{n}.stl" for n in COMPONENTS}
    materials = {n: c["material"] for n, c in subject["components"].items()}
    assert materials == {"femoral_component": "metal", "tibial_tray": "metal",
                         "tibial_insert": "polyethylene", "patellar_button": "polyethylene"}
    assert subject["components"]["tibial_insert"]["frame"] == "tibial_tray"
    params = json.loads((out / "truth" / "parameters.json").read_text())
    assert params["seed"] == 0 and "nominal" in params and "realised" in params
    assert not list(out.parent.glob(".*staging*"))           # nothing left behind
    assert (second / "trials" / "keep.txt").is_file()         # later stages' files are kept
    assert summary["timings_s"]["total_s"] > 0


def test_truth_files_consistent(subject_dirs):
    from kneeflow.meshio import load_mesh

    out = subject_dirs[0]
    poses = json.loads((out / "truth" / "poses.json").read_text())["poses"]
    for name in COMPONENTS:
        cad = load_mesh(out / "cad" / f"{name}.stl")
        placed = load_mesh(out / "truth" / f"{name}.stl")
        assert cad.is_watertight and placed.is_watertight, name
        pose = np.asarray(poses[name])
        mapped = cad.vertices @ pose[:3, :3].T + pose[:3, 3]
        # same vertices up to the float32 storage of STL (order may differ after welding)
        tree = __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(placed.vertices)
        dist, _ = tree.query(mapped)
        assert dist.max() < 1e-6, name
    for name in BONES:
        assert load_mesh(out / "truth" / f"{name}.stl").is_watertight, name


def test_ct_volume(subject_dirs, knee):
    from kneeflow.imaging.phantom import mesh_occupancy
    from kneeflow.imaging.volume import load_volume

    out = subject_dirs[0]
    vol = load_volume(out / "ct.nii.gz", expected_units="mm")
    assert vol.data.dtype == np.int16
    np.testing.assert_allclose(vol.spacing_m, CT_KW["spacing_m"], rtol=1e-6)
    off_diagonal = vol.affine_m[:3, :3] - np.diag(np.diag(vol.affine_m[:3, :3]))
    assert np.abs(off_diagonal).max() > 1e-5                  # oblique grid
    # covers at least 150 mm above and below the joint line, and the leg in x, y
    ii, jj, kk = np.meshgrid(*[[0, n - 1] for n in vol.shape], indexing="ij")
    corners = vol.index_to_world(np.column_stack([ii.ravel(), jj.ravel(), kk.ravel()]))
    assert corners[:, 2].min() < -150 * MM and corners[:, 2].max() > 150 * MM
    placed = knee.placed_components()

    def values(mesh):
        occ = mesh_occupancy(mesh, vol.affine_m, vol.shape, supersample=1)
        return vol.data[occ > 0.999]

    metal = values(placed["femoral_component"])
    assert metal.size > 50 and np.median(metal) > 2500
    assert np.median(values(placed["tibial_tray"])) > 2000
    insert = values(placed["tibial_insert"])
    assert insert.size > 50 and np.median(insert) < 200       # polyethylene is not bone-like
    bone = values(knee.bones["tibia"])
    assert 200 < np.median(bone) < 800                        # cancellous interior
    corner = vol.data[:5, :5, :5]
    assert np.median(corner) < -900                           # air outside the leg


def test_ct_and_files_deterministic(subject_dirs):
    first, second, _ = subject_dirs
    names = ["ct.nii.gz", "subject.json", "truth/poses.json", "truth/parameters.json"]
    names += [f"cad/{n}.stl" for n in COMPONENTS] + [f"truth/{n}.stl" for n in BONES]
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


def test_failed_run_leaves_nothing(tmp_path, monkeypatch, knee):
    import kneeflow.imaging.phantom as phantom

    def broken(*args, **kwargs):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(demo_generate, "build_demo_knee", lambda seed=0: knee)
    monkeypatch.setattr(phantom, "phantom_ct", broken)
    out = tmp_path / "demo"
    with pytest.raises(RuntimeError, match="simulated"):
        generate_demo_subject(out, seed=0, **CT_KW)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
