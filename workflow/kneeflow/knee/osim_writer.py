"""Write an OpenSim-JAM style knee ``.osim`` from a plain description (bodies, joints, strands,
muscles, contact meshes and contact forces).

:func:`kneeflow.ms.generic_model.write_osim` writes an :class:`~kneeflow.ms.osim.OsimModel` but
not the OpenSim-JAM contact elements (``Smith2018ContactMesh``, ``Smith2018ArticularContactForce``);
the knee assembled from segmented meshes needs them, so this module writes the whole file from a
small dictionary (see :func:`write_knee_osim`). The layout follows ``DM.osim`` (Smith et al.
2016): a ``WeldJoint`` from ground to the femur, ``CustomJoint``\\ s for the tibiofemoral and
patellofemoral joints with rotations Z (slope -1), X, Y and translations X, Y, Z, every force in
the ``ForceSet`` and the contact meshes in the ``ContactGeometrySet``. Units SI, angles radians.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(np.asarray(values, dtype=float)))


def _sub(parent, tag, text=None, **attrib):
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = text if isinstance(text, str) else _fmt(text)
    return el


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """Body-fixed X-Y-Z angles (a, b, c) with R = Rx(a) Ry(b) Rz(c) (OpenSim ``orientation``)."""
    b = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
    a = np.arctan2(-R[1, 2], R[2, 2])
    c = np.arctan2(-R[0, 1], R[0, 0])
    return np.array([a, b, c])


def _frame(parent, name, socket_parent, T):
    el = _sub(parent, "PhysicalOffsetFrame", name=name)
    _sub(el, "socket_parent", socket_parent)
    _sub(el, "translation", _fmt(np.asarray(T)[:3, 3]))
    _sub(el, "orientation", _fmt(euler_xyz(np.asarray(T)[:3, :3])))


def _path(parent, points, wraps=()):
    geo = _sub(parent, "GeometryPath", name="geometrypath")
    objs = _sub(_sub(geo, "PathPointSet"), "objects")
    for k, (body, loc) in enumerate(points):
        el = _sub(objs, "PathPoint", name=f"P{k + 1}")
        _sub(el, "socket_parent_frame", f"/bodyset/{body}")
        _sub(el, "location", _fmt(loc))
    wrap_set = _sub(_sub(geo, "PathWrapSet"), "objects")
    for k, wrap in enumerate(wraps):
        el = _sub(wrap_set, "PathWrap", name=f"pathwrap{k + 1}")
        _sub(el, "wrap_object", wrap)
        _sub(el, "method", "hybrid")
        _sub(el, "range", "-1 -1")


def write_knee_osim(spec: dict, path) -> Path:
    """Write the knee described by ``spec`` to ``path`` (temporary name, then rename).

    ``spec`` keys: ``name``, ``credits``, ``publications``; ``bodies``: list of {name, mass,
    mass_center, inertia (3x3), meshes: [file names], wrap_objects: [{name, type "WrapCylinder",
    transform (4x4 in the body), radius, length, quadrant}]}; ``joints``: list of {name, type
    ("WeldJoint"|"CustomJoint"), parent, child (body names or "ground"), parent_offset,
    child_offset (4x4), coordinates: [{name, default, range, axis_kind ("rotation"|"translation")}]
    in the order rotation1-3, translation1-3, ``axes`` (six unit vectors) and ``slopes`` (six)};
    ``ligaments``: list of {name, stiffness, slack_length, transition_strain, damping, points:
    [(body, xyz)], wraps: [wrap object names]}; ``muscles``: list of {name, max_isometric_force, optimal_fiber_length,
    tendon_slack_length, pennation_angle, max_contraction_velocity, points}; ``contact_meshes``:
    list of {name, body, mesh_file, elastic_modulus, poissons_ratio, thickness}; ``contact_forces``:
    list of {name, casting, target, max_proximity}.
    """
    path = Path(path)
    doc = ET.Element("OpenSimDocument", Version="40000")
    root = _sub(doc, "Model", name=spec.get("name", "knee"))
    if spec.get("credits"):
        _sub(root, "credits", spec["credits"])
    if spec.get("publications"):
        _sub(root, "publications", spec["publications"])
    _sub(root, "gravity", _fmt(spec.get("gravity", [0.0, -9.80665, 0.0])))
    _sub(root, "length_units", "meters")
    _sub(root, "force_units", "N")
    _sub(root, "Ground", name="ground")

    bodyset = _sub(_sub(root, "BodySet", name="bodyset"), "objects")
    for b in spec["bodies"]:
        el = _sub(bodyset, "Body", name=b["name"])
        if b.get("meshes"):
            att = _sub(el, "attached_geometry")
            for k, mesh_file in enumerate(b["meshes"]):
                m = _sub(att, "Mesh", name=f"{b['name']}_geom_{k + 1}")
                _sub(m, "socket_frame", "..")
                _sub(m, "scale_factors", "1 1 1")
                _sub(m, "mesh_file", mesh_file)
        if b.get("wrap_objects"):
            wset = _sub(_sub(el, "WrapObjectSet", name="wrapobjectset"), "objects")
            for w in b["wrap_objects"]:
                we = _sub(wset, w["type"], name=w["name"])
                _sub(we, "xyz_body_rotation", _fmt(euler_xyz(np.asarray(w["transform"])[:3, :3])))
                _sub(we, "translation", _fmt(np.asarray(w["transform"])[:3, 3]))
                _sub(we, "active", "true")
                _sub(we, "quadrant", w.get("quadrant", "all"))
                _sub(we, "radius", _fmt(w["radius"]))
                _sub(we, "length", _fmt(w["length"]))
        _sub(el, "mass", _fmt(b["mass"]))
        _sub(el, "mass_center", _fmt(b["mass_center"]))
        inertia = np.asarray(b["inertia"], dtype=float)
        _sub(el, "inertia", _fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2],
                                  inertia[0, 1], inertia[0, 2], inertia[1, 2]]))

    jointset = _sub(_sub(root, "JointSet", name="jointset"), "objects")
    for j in spec["joints"]:
        el = _sub(jointset, j["type"], name=j["name"])
        parent_path = "/ground" if j["parent"] == "ground" else f"/bodyset/{j['parent']}"
        child_path = f"/bodyset/{j['child']}"
        pname, cname = f"{j['parent']}_offset", f"{j['child']}_offset"
        _sub(el, "socket_parent_frame", pname)
        _sub(el, "socket_child_frame", cname)
        if j["type"] == "CustomJoint":
            coords = _sub(el, "coordinates")
            for c in j["coordinates"]:
                ce = _sub(coords, "Coordinate", name=c["name"])
                _sub(ce, "default_value", _fmt(c["default"]))
                _sub(ce, "default_speed_value", "0")
                _sub(ce, "range", _fmt(c["range"]))
                _sub(ce, "clamped", "true")
                _sub(ce, "locked", "false")
                _sub(ce, "prescribed", "false")
        frames = _sub(el, "frames")
        _frame(frames, pname, parent_path, j.get("parent_offset", np.eye(4)))
        _frame(frames, cname, child_path, j.get("child_offset", np.eye(4)))
        if j["type"] != "CustomJoint":
            continue
        st = _sub(el, "SpatialTransform")
        names = ["rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3"]
        for k, axis_name in enumerate(names):
            ta = _sub(st, "TransformAxis", name=axis_name)
            _sub(ta, "coordinates", j["coordinates"][k]["name"])
            _sub(ta, "axis", _fmt(j["axes"][k]))
            fn = _sub(ta, "LinearFunction", name="function")
            _sub(fn, "coefficients", _fmt([j["slopes"][k], 0.0]))

    fset = _sub(_sub(root, "ForceSet", name="forceset"), "objects")
    for mu in spec.get("muscles", []):
        el = _sub(fset, "Millard2012EquilibriumMuscle", name=mu["name"])
        _sub(el, "appliesForce", "true")
        _path(el, mu["points"])
        _sub(el, "max_isometric_force", _fmt(mu["max_isometric_force"]))
        _sub(el, "optimal_fiber_length", _fmt(mu["optimal_fiber_length"]))
        _sub(el, "tendon_slack_length", _fmt(mu["tendon_slack_length"]))
        _sub(el, "pennation_angle_at_optimal", _fmt(mu["pennation_angle"]))
        _sub(el, "max_contraction_velocity", _fmt(mu.get("max_contraction_velocity", 10.0)))
        _sub(el, "ignore_tendon_compliance", "true")
    for lig in spec.get("ligaments", []):
        el = _sub(fset, "Blankevoort1991Ligament", name=lig["name"])
        _sub(el, "appliesForce", "true")
        _path(el, lig["points"], lig.get("wraps", ()))
        _sub(el, "linear_stiffness", _fmt(lig["stiffness"]))
        _sub(el, "transition_strain", _fmt(lig.get("transition_strain", 0.06)))
        _sub(el, "damping_coefficient", _fmt(lig.get("damping", 0.003)))
        _sub(el, "slack_length", _fmt(lig["slack_length"]))
    for cf in spec.get("contact_forces", []):
        el = _sub(fset, "Smith2018ArticularContactForce", name=cf["name"])
        _sub(el, "appliesForce", "true")
        _sub(el, "socket_target_mesh", f"/contactgeometryset/{cf['target']}")
        _sub(el, "socket_casting_mesh", f"/contactgeometryset/{cf['casting']}")
        _sub(el, "min_proximity", "0")
        _sub(el, "max_proximity", _fmt(cf.get("max_proximity", 0.02)))
        _sub(el, "elastic_foundation_formulation", cf.get("formulation", "linear"))
        _sub(el, "use_lumped_contact_model", "true")

    if spec.get("contact_meshes"):
        cset = _sub(_sub(root, "ContactGeometrySet", name="contactgeometryset"), "objects")
        for cm in spec["contact_meshes"]:
            el = _sub(cset, "Smith2018ContactMesh", name=cm["name"])
            _sub(el, "socket_frame", f"/bodyset/{cm['body']}")
            _sub(el, "location", "0 0 0")
            _sub(el, "orientation", "0 0 0")
            _sub(el, "mesh_file", cm["mesh_file"])
            _sub(el, "elastic_modulus", _fmt(cm["elastic_modulus"]))
            _sub(el, "poissons_ratio", _fmt(cm["poissons_ratio"]))
            _sub(el, "thickness", _fmt(cm["thickness"]))
            _sub(el, "scale_factors", "1 1 1")

    ET.indent(doc, space="\t")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    ET.ElementTree(doc).write(tmp, encoding="UTF-8", xml_declaration=True)
    os.replace(tmp, path)
    return path
