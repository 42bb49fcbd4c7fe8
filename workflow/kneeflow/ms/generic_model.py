"""The project's own generic lower-limb model: a readable YAML description turned into an OsimModel.

``load_generic_model(path=None, mass_kg=75.0, height_m=1.75)`` reads
``kneeflow/ms/data/generic_lower_limb.yaml`` (or ``path``) and builds the very dataclasses
:func:`kneeflow.ms.osim.parse_osim` returns, so every downstream function (kinematics, paths,
inverse kinematics, static optimisation, ...) works on it unchanged. ``write_osim(model, path)``
writes an OpenSim 4 ``.osim`` of it (or of any :class:`~kneeflow.ms.osim.OsimModel`) for OpenSim
users; reading that file back with ``parse_osim`` gives the same model.

The model (see the YAML file's header for every value and its source):

* 14 bodies: pelvis, torso (head, arms and trunk above the lumbar joint as one segment), and per
  side femur, patella, tibia, talus, calcaneus, toes. Masses, centres of mass and inertias from
  de Leva (1996) for the reference subject (75 kg, 1.75 m).
* Joints (OpenSim ``CustomJoint`` semantics, coordinate names as in OpenSim-JAM / the DM model):
  pelvis 6 DOF to ground, lumbar 3 rotations, hips 3 rotations, a 6-DOF tibiofemoral joint
  (``knee_flex, knee_add, knee_rot, knee_tx, knee_ty, knee_tz``), a 6-DOF patellofemoral joint
  (``pf_flex, pf_rot, pf_tilt, pf_tx, pf_ty, pf_tz``), ankle, subtalar and metatarsophalangeal pins
  (axes of Inman 1976 as used by Delp et al. 1990).
* Secondary knee kinematics. ``secondary="coupled"`` (default): ``CoordinateCouplerConstraint``\\ s
  (enforced) make ``knee_add, knee_rot, knee_tx, knee_ty`` and ``pf_flex, pf_tx, pf_ty`` functions
  of ``knee_flex`` (the Walker et al. 1988 knee and the patellar path of Rajagopal et al. 2016), and
  ``knee_tz, pf_rot, pf_tilt, pf_tz`` are locked at their defaults, so the knee moves as a 1-DOF
  joint, as in gait models. ``secondary="free"``: the couplers are kept but not enforced and no
  coordinate is locked (what a knee-mechanics solver that balances the secondary DOF wants).
* 34 Millard2012EquilibriumMuscle per side (Rajagopal et al. 2016 parameters and paths), the
  quadriceps inserting on the patella; the passive fibre curves of 20 of them shifted so that the
  relaxed muscles' hip, knee and ankle moments match Riener & Edrich (1999) (a muscle's
  ``fiber_force_length_curve``; fitted by ``benchmarks/passive_moments.py --fit``); a patellar tendon (3 strands) and the cruciate and collateral
  ligaments as ``Blankevoort1991Ligament`` strands; one wrap cylinder per side (gastrocnemius over
  the femoral condyles); a common lower-limb marker set.

Scaling (both for the reference subject, from the source model, and for any other subject):

* The file's geometry (joint frames, path points, markers, wrap surfaces, coupled translations) is
  that of the source model (Rajagopal et al. 2016, 1.70 m). Each body carries ``scale`` (x, y, z)
  mapping it to the 1.75 m reference; on load every location in that body is multiplied by it.
* For a subject of height ``H`` and mass ``M`` the scaling is uniform: every length (geometry,
  coordinate ranges and defaults of translational coordinates, coupled translations, optimal fibre
  and tendon slack lengths, ligament slack lengths) is multiplied by ``H / 1.75``, every mass by
  ``M / 75``, every inertia by ``(M / 75) (H / 1.75)**2``. Angles, maximum isometric forces and
  ligament stiffnesses are unchanged (as the OpenSim Scale tool does).
* Optimal fibre and tendon slack lengths are scaled as the OpenSim Scale tool does: by the ratio of
  the musculotendon length at the default pose after scaling to that before (here with straight
  lines through the path points; wraps are ignored for this ratio).
* Ligament slack lengths follow from each strand's reference strain at the default pose:
  ``l0 = l_ref / (1 + e_ref)`` (straight-line ``l_ref``), so they scale with the geometry.

The left side is generated on load as the mirror image (z -> -z) of the right side: names ending in
``_r`` become ``_l``, markers ``R.*`` become ``L.*``; points and frames are reflected, rotation axes
map to ``-M a`` and translation axes to ``M t`` (``M = diag(1, 1, -1)``) so that every left
coordinate has the anatomical meaning of its right counterpart.
"""

from __future__ import annotations

import copy
import math
import os
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError
from .functions import (Constant, Function, LinearFunction, MultiplierFunction, PiecewiseConstantFunction,
                        PiecewiseLinearFunction, PolynomialFunction, Sine, SimmSpline)
from .osim import (_LIGAMENT_DEFAULTS, _MUSCLE_DEFAULTS, Body, Coordinate, CoordinateCoupler, Frame,
                   GeometryPath, Joint, Ligament, Marker, Muscle, OsimModel, PathPoint, PathWrap,
                   TransformAxis, WrapObject, euler_xyz_matrix)
from .kinematics import body_transforms, joint_transform

__all__ = ["DEFAULT_YAML", "REFERENCE_HEIGHT_M", "REFERENCE_MASS_KG", "load_generic_spec",
           "load_generic_model", "generic_model_summary", "generic_model_sources", "write_osim",
           "de_leva_inertial_parameters", "DE_LEVA_MALE"]

DEFAULT_YAML = Path(__file__).resolve().parent / "data" / "generic_lower_limb.yaml"
REFERENCE_HEIGHT_M = 1.75
REFERENCE_MASS_KG = 75.0

_M = np.diag([1.0, 1.0, -1.0])
_AXIS_NAMES = ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3")

# de Leva P (1996) Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters. J Biomech
# 29:1223-1230, Table 4 (males): mass (% body mass), CM position (% of segment length from the
# first (proximal/cranial) end point), radii of gyration (% of segment length) about the sagittal
# (medio-lateral), transverse (antero-posterior) and longitudinal axes, segment length (mm) of the
# mean subject (stature 1741 mm).
DE_LEVA_MALE = {
    #            mass   cm     r_sag  r_trans r_long  length_mm  end points
    "head":      (6.94, 50.02, 30.3, 31.5, 26.1, 242.9),   # VERT - CERV (head and neck)
    "upper_trunk": (15.96, 50.66, 50.5, 32.0, 46.5, 242.1),  # CERV - XYPH
    "middle_trunk": (16.33, 45.02, 48.2, 38.3, 46.8, 215.5),  # XYPH - OMPH
    "lower_trunk": (11.17, 61.15, 61.5, 55.1, 58.7, 145.7),   # OMPH - MIDH
    "upper_arm": (2.71, 57.72, 28.5, 26.9, 15.8, 281.7),   # SJC - EJC
    "forearm":   (1.62, 45.74, 27.6, 26.5, 12.1, 268.9),   # EJC - WJC
    "hand":      (0.61, 79.00, 62.8, 51.3, 40.1, 86.2),    # WJC - MET3
    "thigh":     (14.16, 40.95, 32.9, 32.9, 14.9, 422.2),  # HJC - KJC
    "shank":     (4.33, 44.59, 25.5, 24.9, 10.3, 434.0),   # KJC - LMAL
    "foot":      (1.37, 44.15, 25.7, 24.5, 12.4, 258.1),   # HEEL - TTIP
}
DE_LEVA_STATURE_MM = 1741.0


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------


def _err(path, field, expected, found=None):
    return InputError(path, field, expected, None if found is None else str(found))


def _vec(value, n, path, field) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise _err(path, field, f"{n} numbers", repr(value)) from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise _err(path, field, f"{n} finite numbers", repr(value))
    return arr


def _num(value, path, field) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise _err(path, field, "a number", repr(value)) from None
    if not math.isfinite(out):
        raise _err(path, field, "a finite number", repr(value))
    return out


def _mirror_name(name: str) -> str:
    if name.endswith("_r"):
        return name[:-2] + "_l"
    if name.startswith("R."):
        return "L." + name[2:]
    return name


def _is_right(name: str) -> bool:
    return name.endswith("_r") or name.startswith("R.")


def _offset(location, orientation_deg) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = euler_xyz_matrix(np.radians(orientation_deg))
    out[:3, 3] = location
    return out


def _euler_xyz(R: np.ndarray) -> np.ndarray:
    """Body-fixed X-Y-Z angles (rad) of a rotation matrix, R = Rx(a) Ry(b) Rz(c)."""
    b = math.asin(max(-1.0, min(1.0, float(R[0, 2]))))
    if abs(math.cos(b)) > 1e-10:
        a = math.atan2(-R[1, 2], R[2, 2])
        c = math.atan2(-R[0, 1], R[0, 0])
    else:                                   # gimbal lock: put everything in a
        a = math.atan2(R[2, 1], R[1, 1])
        c = 0.0
    return np.array([a, b, c])


def _straight_length(points: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


# ---------------------------------------------------------------------------------------------
# the YAML specification
# ---------------------------------------------------------------------------------------------

_REQUIRED = ("name", "reference_subject", "source_geometry", "references", "bodies", "joints",
             "muscles", "ligaments", "markers")


def load_generic_spec(path=None) -> dict:
    """The generic model's YAML file as a dict (validated top level; nothing converted yet)."""
    path = Path(path) if path is not None else DEFAULT_YAML
    if not path.is_file():
        raise _err(path, "file", "an existing generic-model YAML file", "no such file")
    try:
        spec = yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as exc:
        raise _err(path, "YAML", "well-formed YAML", str(exc).splitlines()[0]) from None
    if not isinstance(spec, dict):
        raise _err(path, "top level", "a mapping", type(spec).__name__)
    missing = [k for k in _REQUIRED if k not in spec]
    if missing:
        raise _err(path, ", ".join(missing), "the generic-model sections " + ", ".join(_REQUIRED), "missing")
    for section in ("reference_subject", "bodies", "joints", "muscles", "ligaments", "markers"):
        if not isinstance(spec[section], dict):
            raise _err(path, section, "a mapping", type(spec[section]).__name__)
    for key in ("height_m", "mass_kg"):
        _num(spec["reference_subject"].get(key), path, f"reference_subject/{key}")
    spec["_path"] = str(path)
    return spec


def _mirror_point(entry):
    try:
        body, x, y, z = entry
        return [_mirror_name(str(body)), float(x), float(y), -float(z)]
    except (TypeError, ValueError):
        return entry                # malformed: reported with its field when the path is read


def _mirror_frame(frame: dict) -> dict:
    """A joint frame {location, orientation (deg)} reflected: X -> M X M."""
    T = _offset(frame.get("location", [0, 0, 0]), frame.get("orientation", [0, 0, 0]))
    R = _M @ T[:3, :3] @ _M
    return {"location": (_M @ T[:3, 3]).tolist(), "orientation": np.degrees(_euler_xyz(R)).tolist()}


def _mirror_quadrant(q: str) -> str:
    q = str(q)
    if q.endswith("z") and q[:1] in "+-":
        return ("-" if q[0] == "+" else "+") + q[1:]
    return q


def _expand_mirror(spec: dict) -> dict:
    """Add the left side: the mirror image of every right (``_r`` / ``R.``) item, listed after it all."""
    spec = copy.deepcopy(spec)

    def with_left(items: dict, mirror) -> dict:
        out = dict(items)
        for name, item in items.items():
            if _is_right(name):
                out[_mirror_name(name)] = mirror(copy.deepcopy(item))
        return out

    def body(m):
        if "mass_center" in m:
            m["mass_center"] = (_M @ np.asarray(m["mass_center"], float)).tolist()
        if "inertia" in m and len(m["inertia"]) == 6:
            ixx, iyy, izz, ixy, ixz, iyz = m["inertia"]
            m["inertia"] = [ixx, iyy, izz, ixy, -ixz, -iyz]
        wraps = {}
        for k, w in (m.get("wrap_objects") or {}).items():
            wf = _mirror_frame({"location": w.get("translation", [0, 0, 0]),
                                "orientation": w.get("rotation", [0, 0, 0])})
            w["translation"], w["rotation"] = wf["location"], wf["orientation"]
            w["quadrant"] = _mirror_quadrant(w.get("quadrant", "all"))
            wraps[_mirror_name(k)] = w
        m["wrap_objects"] = wraps
        return m

    def joint(m):
        m["parent"], m["child"] = _mirror_name(m["parent"]), _mirror_name(m["child"])
        for key in ("parent_frame", "child_frame"):
            if key in m:
                m[key] = _mirror_frame(m[key])
        for i, ax in enumerate(m.get("axes") or []):
            a = np.asarray(ax["axis"], float)
            ax["axis"] = ((-_M @ a) if i < 3 else (_M @ a)).tolist()
            if "coordinate" in ax:
                ax["coordinate"] = _mirror_name(ax["coordinate"])
        m["coordinates"] = {_mirror_name(k): v for k, v in (m.get("coordinates") or {}).items()}
        return m

    def coupler(m):
        m["independent"] = _mirror_name(m["independent"])
        if "length_scale" in m:
            m["length_scale"] = [_mirror_name(m["length_scale"][0]), m["length_scale"][1]]
        return m

    def path_item(m):
        m["path"] = [_mirror_point(p) for p in m.get("path") or []]
        m["wraps"] = [_mirror_name(w) for w in m.get("wraps") or []]
        return m

    spec["bodies"] = with_left(spec["bodies"], body)
    spec["joints"] = with_left(spec["joints"], joint)
    spec["couplers"] = with_left(spec.get("couplers") or {}, coupler)
    locked = list(spec.get("locked_when_coupled") or [])
    spec["locked_when_coupled"] = locked + [_mirror_name(n) for n in locked if _is_right(n)]
    spec["muscles"] = with_left(spec["muscles"], path_item)
    spec["ligaments"] = with_left(spec["ligaments"], path_item)
    spec["markers"] = with_left(spec["markers"], _mirror_point)
    return spec


# ---------------------------------------------------------------------------------------------
# building the OsimModel
# ---------------------------------------------------------------------------------------------


class _Builder:
    def __init__(self, spec: dict, height_ratio: float, mass_ratio: float, geometry_scaled: bool,
                 secondary: str):
        self.spec = spec
        self.path = spec.get("_path")
        self.h = height_ratio
        self.m = mass_ratio
        self.geometry_scaled = geometry_scaled
        self.secondary = secondary
        self.scales: dict[str, np.ndarray] = {"ground": np.ones(3) * height_ratio}
        for name, b in spec["bodies"].items():
            s = _vec(b.get("scale", [1, 1, 1]), 3, self.path, f"bodies/{name}/scale")
            self.scales[name] = (s if geometry_scaled else np.ones(3)) * height_ratio

    # geometry of a body: a location given in the source model's frame of that body
    def loc(self, body: str, xyz, field: str) -> np.ndarray:
        if body not in self.scales:
            raise _err(self.path, field, "the name of a body of the model (or ground)", repr(body))
        return self.scales[body] * _vec(xyz, 3, self.path, field)

    def build(self) -> OsimModel:
        spec, path = self.spec, self.path
        ground = Body(name="ground", path="/ground", mass=0.0, mass_center=np.zeros(3), inertia=np.zeros((3, 3)))
        frames = {"/ground": Frame(name="ground", path="/ground", body="ground", transform=np.eye(4))}
        bodies = {}
        for name, b in spec["bodies"].items():
            where = f"bodies/{name}"
            ixx, iyy, izz, ixy, ixz, iyz = _vec(b.get("inertia"), 6, path, f"{where}/inertia")
            inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]) * self.m * self.h ** 2
            bodies[name] = Body(name=name, path=f"/bodyset/{name}",
                                mass=_num(b.get("mass"), path, f"{where}/mass") * self.m,
                                mass_center=_vec(b.get("mass_center"), 3, path, f"{where}/mass_center") * self.h,
                                inertia=inertia)
            frames[f"/bodyset/{name}"] = Frame(name=name, path=f"/bodyset/{name}", body=name, transform=np.eye(4))

        wrap_objects = {}
        for bname, b in spec["bodies"].items():
            for wname, w in (b.get("wrap_objects") or {}).items():
                where = f"bodies/{bname}/wrap_objects/{wname}"
                wtype = w.get("type", "WrapCylinder")
                translation = self.loc(bname, w.get("translation", [0, 0, 0]), f"{where}/translation")
                rot = np.radians(_vec(w.get("rotation", [0, 0, 0]), 3, path, f"{where}/rotation"))
                iso = float(np.prod(self.scales[bname])) ** (1.0 / 3.0)   # sizes: the body's mean scale
                if wtype == "WrapCylinder":
                    dims = {"radius": _num(w.get("radius"), path, f"{where}/radius") * iso,
                            "length": _num(w.get("length", 1.0), path, f"{where}/length") * iso}
                elif wtype == "WrapSphere":
                    dims = {"radius": _num(w.get("radius"), path, f"{where}/radius") * iso}
                elif wtype == "WrapEllipsoid":
                    dims = {"radii": _vec(w.get("radii"), 3, path, f"{where}/radii") * self.scales[bname]}
                else:
                    raise _err(path, f"{where}/type", "WrapCylinder, WrapSphere or WrapEllipsoid", wtype)
                T = np.eye(4)
                T[:3, :3] = euler_xyz_matrix(rot)
                T[:3, 3] = translation
                wrap_objects[wname] = WrapObject(name=wname, type=wtype, frame=f"/bodyset/{bname}", body=bname,
                                                 xyz_body_rotation=rot, translation=translation,
                                                 quadrant=str(w.get("quadrant", "all")),
                                                 active=bool(w.get("active", True)), dimensions=dims, transform=T)

        joints, coordinates = {}, {}
        coord_specs = {}
        for jname, j in spec["joints"].items():
            joint, coords = self.joint(jname, j, bodies, frames)
            joints[jname] = joint
            for c in coords:
                if c.name in coordinates:
                    raise _err(path, f"joints/{jname}/coordinates", "coordinate names unique in the model",
                               repr(c.name))
                coordinates[c.name] = c
                coord_specs[c.name] = (j.get("coordinates") or {}).get(c.name) or {}
        joint_order = self.order(joints)

        constraints = []
        for dep, c in (spec.get("couplers") or {}).items():
            where = f"couplers/{dep}"
            indep = c.get("independent")
            if dep not in coordinates or indep not in coordinates:
                raise _err(path, where, "dependent and independent coordinates of the model", f"{dep}, {indep}")
            coeffs = _vec(c.get("polynomial"), len(c.get("polynomial") or []), path, f"{where}/polynomial")
            if coeffs.size == 0:
                raise _err(path, f"{where}/polynomial", "polynomial coefficients (constant term first)", "none")
            factor = 1.0
            if coordinates[dep].motion_type == "translational":
                body, axis = c.get("length_scale", [None, None])
                if body not in self.scales or axis not in ("x", "y", "z"):
                    raise _err(path, f"{where}/length_scale", "[body, x|y|z] for a translational coordinate",
                               c.get("length_scale"))
                factor = float(self.scales[body]["xyz".index(axis)])
            func = PolynomialFunction(coeffs[::-1] * factor)     # OpenSim: highest power first
            constraints.append(CoordinateCoupler(name=f"{dep}_coupler", independent=[indep], dependent=dep,
                                                 function=func, enforced=self.secondary == "coupled"))
        if self.secondary == "coupled":
            for name in spec.get("locked_when_coupled", []):
                if name not in coordinates:
                    raise _err(path, "locked_when_coupled", "coordinates of the model", repr(name))
                coordinates[name].locked = True

        markers = {}
        for name, entry in spec["markers"].items():
            if not isinstance(entry, (list, tuple)) or len(entry) != 4:
                raise _err(path, f"markers/{name}", "[body, x, y, z]", entry)
            body, *xyz = entry
            loc = self.loc(body, xyz, f"markers/{name}")
            fpath = "/ground" if body == "ground" else f"/bodyset/{body}"
            markers[name] = Marker(name=name, frame=fpath, body=body, location=loc, location_in_body=loc.copy())

        muscles = {}
        base_props = dict(_MUSCLE_DEFAULTS["Millard2012EquilibriumMuscle"])
        # activations bounded by [0, 1] in static optimisation (Anderson & Pandy 2001), written
        # explicitly: OpenSim's Millard default floor is min_control = minimum_activation = 0.01
        # (a zero minimum activation needs fibre damping, kept at Millard's 0.1)
        base_props.update({"min_control": 0.0, "max_control": 1.0, "minimum_activation": 0.0,
                           "fiber_damping": 0.1})
        for name, mu in spec["muscles"].items():
            where = f"muscles/{name}"
            muscles[name] = Muscle(
                name=name, type="Millard2012EquilibriumMuscle",
                max_isometric_force=_num(mu.get("max_isometric_force"), path, f"{where}/max_isometric_force"),
                optimal_fiber_length=_num(mu.get("optimal_fiber_length"), path, f"{where}/optimal_fiber_length"),
                tendon_slack_length=_num(mu.get("tendon_slack_length"), path, f"{where}/tendon_slack_length"),
                pennation_angle_at_optimal=math.radians(_num(mu.get("pennation_angle", 0.0), path,
                                                             f"{where}/pennation_angle")),
                max_contraction_velocity=_num(mu.get("max_contraction_velocity", 10.0), path,
                                              f"{where}/max_contraction_velocity"),
                path=self.geometry_path(mu, where, wrap_objects), properties=dict(base_props),
                curves=_fiber_force_length_curve(mu, path, where))

        ligaments = {}
        for name, lig in spec["ligaments"].items():
            where = f"ligaments/{name}"
            ligaments[name] = Ligament(
                name=name, linear_stiffness=_num(lig.get("linear_stiffness"), path, f"{where}/linear_stiffness"),
                slack_length=float("nan"),
                transition_strain=_num(lig.get("transition_strain", _LIGAMENT_DEFAULTS["transition_strain"]),
                                       path, f"{where}/transition_strain"),
                damping=_num(lig.get("damping", _LIGAMENT_DEFAULTS["damping_coefficient"]), path,
                             f"{where}/damping"),
                path=self.geometry_path(lig, where, wrap_objects))

        model = OsimModel(
            name=str(spec["name"]), path=str(path), gravity=_vec(spec.get("gravity", [0, -9.80665, 0]), 3, path,
                                                                "gravity"),
            ground=ground, bodies=bodies, frames=frames, joints=joints, coordinates=coordinates,
            constraints=constraints, markers=markers, muscles=muscles, ligaments=ligaments,
            wrap_objects=wrap_objects, contact_meshes={}, contact_geometry={}, contact_forces={}, forces={},
            joint_order=joint_order)
        self.defaults(model, coord_specs)
        return model

    def joint(self, jname, j, bodies, frames):
        path = self.path
        where = f"joints/{jname}"
        parent, child = j.get("parent"), j.get("child")
        for key, b in (("parent", parent), ("child", child)):
            if b != "ground" and b not in bodies:
                raise _err(path, f"{where}/{key}", "the name of a body of the model (or ground)", repr(b))
        offsets = {}
        for key, body in (("parent_frame", parent), ("child_frame", child)):
            fr = j.get(key) or {}
            loc = self.loc(body, fr.get("location", [0, 0, 0]), f"{where}/{key}/location")
            ori = _vec(fr.get("orientation", [0, 0, 0]), 3, path, f"{where}/{key}/orientation")
            T = _offset(loc, ori)
            if not fr:                                  # no offset: the body's own frame
                fpath = "/ground" if body == "ground" else f"/bodyset/{body}"
            else:
                fname = f"{body}_offset"
                fpath = f"/jointset/{jname}/{fname}"
                parent_path = "/ground" if body == "ground" else f"/bodyset/{body}"
                frames[fpath] = Frame(name=fname, path=fpath, body=body, transform=T, parent=parent_path,
                                      offset=T.copy(), translation=loc.copy(), orientation=np.radians(ori))
            offsets[key] = (fpath, T)
        axes_spec = j.get("axes")
        if not isinstance(axes_spec, list) or len(axes_spec) != 6:
            raise _err(path, f"{where}/axes", "six transform axes (rotation1-3, translation1-3)", axes_spec)
        axes, order = [], []
        for i, ax in enumerate(axes_spec):
            awhere = f"{where}/axes/{_AXIS_NAMES[i]}"
            vec = _vec(ax.get("axis"), 3, path, f"{awhere}/axis")
            norm = float(np.linalg.norm(vec))
            if not norm > 0:
                raise _err(path, f"{awhere}/axis", "a non-zero axis", vec)
            coord = ax.get("coordinate")
            if coord:
                func = LinearFunction(_num(ax.get("slope", 1.0), path, f"{awhere}/slope"), 0.0)
                coords = (coord,)
                if coord not in order:
                    order.append(coord)
            else:
                func = Constant(_num(ax.get("value", 0.0), path, f"{awhere}/value"))
                coords = ()
            axes.append(TransformAxis(_AXIS_NAMES[i], coords, vec / norm, func, i < 3))
        declared = j.get("coordinates") or {}
        unknown = [c for c in declared if c not in order]
        if unknown:
            raise _err(path, f"{where}/coordinates", "coordinates that drive a transform axis", ", ".join(unknown))
        coords = []
        for c in order:
            cs = declared.get(c) or {}
            rotational = any(c in a.coordinates for a in axes[:3])
            unit = math.radians if rotational else (lambda v: v * self.h)
            rng = _vec(cs.get("range", [-180, 180] if rotational else [-1, 1]), 2, path,
                       f"{where}/coordinates/{c}/range")
            default = cs.get("default", 0.0)
            coords.append(Coordinate(
                name=c, joint=jname,
                default_value=unit(_num(default, path, f"{where}/coordinates/{c}/default"))
                if not isinstance(default, str) else 0.0,
                range=np.array([unit(rng[0]), unit(rng[1])]), clamped=bool(cs.get("clamped", False)),
                locked=bool(cs.get("locked", False)), prescribed=False,
                motion_type="rotational" if rotational else "translational"))
        (ppath, PT), (cpath, CT) = offsets["parent_frame"], offsets["child_frame"]
        joint = Joint(name=jname, type="CustomJoint", parent_frame=ppath, child_frame=cpath,
                      parent_body=parent, child_body=child, parent_offset=PT, child_offset=CT,
                      coordinates=order, axes=axes)
        return joint, coords

    def order(self, joints):
        placed, order = {"ground"}, []
        remaining = dict(joints)
        while remaining:
            progressed = False
            for name, j in list(remaining.items()):
                if j.parent_body in placed:
                    placed.add(j.child_body)
                    order.append(name)
                    del remaining[name]
                    progressed = True
            if not progressed:
                raise _err(self.path, "joints", "a tree of joints from ground (each parent placed first)",
                           ", ".join(remaining))
        return order

    def geometry_path(self, item, where, wrap_objects) -> GeometryPath:
        pts = item.get("path")
        if not isinstance(pts, list) or len(pts) < 2:
            raise _err(self.path, f"{where}/path", "at least two points [body, x, y, z]", pts)
        points = []
        for k, entry in enumerate(pts):
            if not isinstance(entry, (list, tuple)) or len(entry) != 4:
                raise _err(self.path, f"{where}/path/{k}", "[body, x, y, z]", entry)
            body, *xyz = entry
            loc = self.loc(body, xyz, f"{where}/path/{k}")
            points.append(PathPoint(name=f"{where.split('/')[-1]}-P{k + 1}", type="PathPoint",
                                    frame=f"/bodyset/{body}", body=body, location=loc))
        wraps = []
        for w in item.get("wraps", []) or []:
            if w not in wrap_objects:
                raise _err(self.path, f"{where}/wraps", "names of wrap objects of the model", repr(w))
            wraps.append(PathWrap(wrap_object=w, method="hybrid", range=(-1, -1), name=f"{w}_wrap"))
        return GeometryPath(points=points, wraps=wraps)

    def defaults(self, model: OsimModel, coord_specs: dict):
        # dependent coordinates of couplers (enforced or not): their value at the independent's default
        for c in model.constraints:
            x = model.coordinates[c.independent[0]].default_value
            model.coordinates[c.dependent].default_value = float(c.scale_factor * c.function.evaluate(x))
        # pelvis height: the lowest calcaneus origin on the ground
        auto = [n for n, cs in coord_specs.items() if cs.get("default") == "ground_contact"]
        for name in auto:
            model.coordinates[name].default_value = 0.0
            poses = body_transforms(model)
            lowest = min(T[1, 3] for b, T in poses.items() if b.startswith("calcn"))
            model.coordinates[name].default_value = -float(lowest)


def _path_length_at_default(model: OsimModel, path: GeometryPath, poses) -> float:
    pts = []
    for p in path.points:
        T = poses[p.body]
        pts.append(T[:3, :3] @ (p.frame_in_body[:3, :3] @ p.location + p.frame_in_body[:3, 3]) + T[:3, 3])
    return _straight_length(np.array(pts))


def _fiber_force_length_curve(muscle: dict, path, where: str) -> dict:
    """A muscle's ``fiber_force_length_curve`` entry as the Muscle's curves (OpenSim's
    ``FiberForceLengthCurve`` strains; absent: OpenSim's defaults 0 and 0.7)."""
    entry = muscle.get("fiber_force_length_curve")
    if entry is None:
        return {}
    keys = ("strain_at_zero_force", "strain_at_one_norm_force")
    if not isinstance(entry, dict) or set(entry) != set(keys):
        raise _err(path, f"{where}/fiber_force_length_curve", "{strain_at_zero_force, strain_at_one_norm_force}",
                   entry)
    e0 = _num(entry["strain_at_zero_force"], path, f"{where}/fiber_force_length_curve/strain_at_zero_force")
    e1 = _num(entry["strain_at_one_norm_force"], path, f"{where}/fiber_force_length_curve/strain_at_one_norm_force")
    if not 0.0 <= e0 < e1:
        raise _err(path, f"{where}/fiber_force_length_curve", "0 <= strain_at_zero_force < strain_at_one_norm_force",
                   entry)
    return {"FiberForceLengthCurve": {"strain_at_zero_force": e0, "strain_at_one_norm_force": e1}}


def load_generic_model(path=None, mass_kg: float = REFERENCE_MASS_KG, height_m: float = REFERENCE_HEIGHT_M,
                       secondary: str = "coupled") -> OsimModel:
    """The generic lower-limb model as an :class:`~kneeflow.ms.osim.OsimModel` (SI units, radians).

    ``path``: the YAML file (default: the packaged ``generic_lower_limb.yaml``). ``mass_kg``,
    ``height_m``: the subject; the model is scaled uniformly from the 75 kg, 1.75 m reference
    (lengths x H/1.75, masses x M/75, inertias x (M/75)(H/1.75)^2). ``secondary``: ``"coupled"``
    (enforced couplers, uncoupled secondary knee coordinates locked) or ``"free"``.
    """
    spec = load_generic_spec(path)
    where = spec["_path"]
    mass_kg = _num(mass_kg, None, "mass_kg")
    height_m = _num(height_m, None, "height_m")
    if not mass_kg > 0 or not height_m > 0:
        raise _err(None, "mass_kg / height_m", "positive subject mass and height", f"{mass_kg}, {height_m}")
    if secondary not in ("coupled", "free"):
        raise _err(None, "secondary", "'coupled' or 'free'", repr(secondary))
    full = _expand_mirror(spec)
    ref_h = _num(spec["reference_subject"]["height_m"], where, "reference_subject/height_m")
    ref_m = _num(spec["reference_subject"]["mass_kg"], where, "reference_subject/mass_kg")
    h, m = height_m / ref_h, mass_kg / ref_m
    model = _Builder(full, h, m, True, secondary).build()
    source = _Builder(full, 1.0, 1.0, False, secondary).build()      # the source model's geometry

    # OpenSim Scale-tool rule for fibre and tendon lengths: ratio of musculotendon lengths
    poses, poses_src = body_transforms(model), body_transforms(source)
    for name, mu in model.muscles.items():
        ratio = (_path_length_at_default(model, mu.path, poses)
                 / _path_length_at_default(source, source.muscles[name].path, poses_src))
        mu.optimal_fiber_length *= ratio
        mu.tendon_slack_length *= ratio
    # ligament slack lengths from the reference strain at the default pose
    for name, lig in model.ligaments.items():
        e_ref = _num(full["ligaments"][name].get("reference_strain", 0.0), where,
                     f"ligaments/{name}/reference_strain")
        if not e_ref > -1:
            raise _err(where, f"ligaments/{name}/reference_strain", "a strain > -1", e_ref)
        lig.slack_length = _path_length_at_default(model, lig.path, poses) / (1.0 + e_ref)
    return model


# ---------------------------------------------------------------------------------------------
# anthropometry (de Leva 1996): the derivation of the inertial values written in the YAML file
# ---------------------------------------------------------------------------------------------


def _segment(name, mass_kg, length_m):
    pm, _cm, rs, rt, rl, _L = DE_LEVA_MALE[name]
    m = pm / 100.0 * mass_kg
    # x: antero-posterior (transverse radius), y: longitudinal, z: medio-lateral (sagittal radius)
    return m, np.diag([m * (rt / 100 * length_m) ** 2, m * (rl / 100 * length_m) ** 2,
                       m * (rs / 100 * length_m) ** 2])


def de_leva_inertial_parameters(spec: dict | None = None, mass_kg: float = REFERENCE_MASS_KG,
                                height_m: float = REFERENCE_HEIGHT_M) -> dict:
    """Masses, centres of mass and inertias of the right-side and central bodies from de Leva (1996).

    This is how the inertial values in ``generic_lower_limb.yaml`` were obtained (the unit tests
    check that they agree). Segment lengths are de Leva's mean male lengths scaled by stature
    (``height_m`` / 1.741 m); a segment's centre of mass lies on the line between its joint centres
    in the model (hip to knee, knee to ankle, ...), its inertia tensor is diagonal in the body frame
    with the radii of gyration about the medio-lateral (z), antero-posterior (x) and longitudinal (y)
    axes. Returned: ``{body: {"mass", "mass_center", "inertia" (ixx, iyy, izz, ixy, ixz, iyz)}}``.

    Assumptions (stated in the YAML file as well): pelvis = de Leva's lower trunk (OMPH-MIDH), with
    its axis vertical through the midpoint of the hip centres; torso = upper and middle trunk, head
    and neck and both arms hanging at the sides, composite about its centre of mass, the lumbar
    joint taken at the omphalion level; the patella's (assumed) mass taken out of the thigh;
    the foot split into talus, calcaneus and toes in the proportions of the Delp et al. 1990 model
    (0.1 : 1.25 : 0.2166 kg), calcaneus and toes with that share of the foot inertia, the talus a
    solid sphere of radius 25 mm.
    """
    spec = spec if spec is not None else load_generic_spec()
    f = height_m / (DE_LEVA_STATURE_MM / 1000.0)
    L = {k: v[5] / 1000.0 * f for k, v in DE_LEVA_MALE.items()}
    cm = {k: v[1] / 100.0 for k, v in DE_LEVA_MALE.items()}
    hr = height_m / _num(spec["reference_subject"]["height_m"], None, "height_m")
    bodies, joints = spec["bodies"], spec["joints"]

    def jloc(joint, key="parent_frame"):
        body = joints[joint]["parent"]
        return (np.asarray(joints[joint][key].get("location", [0, 0, 0]), float)
                * np.asarray(bodies[body].get("scale", [1, 1, 1]), float) * hr)

    def pack(m, c, I):
        return {"mass": m, "mass_center": np.asarray(c, float),
                "inertia": np.array([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}

    out = {}
    # pelvis: lower trunk, axis vertical through the mid-hip point
    hip = jloc("hip_r")
    midh = np.array([hip[0], hip[1], 0.0])
    m, I = _segment("lower_trunk", mass_kg, L["lower_trunk"])
    out["pelvis"] = pack(m, midh + np.array([0, (1 - cm["lower_trunk"]) * L["lower_trunk"], 0]), I)

    # torso composite: origin (lumbar joint) at OMPH; segments along +y; arms at the shoulders
    parts = []
    y_xyph = L["middle_trunk"]
    y_cerv = y_xyph + L["upper_trunk"]
    for seg, top in (("middle_trunk", y_xyph), ("upper_trunk", y_cerv), ("head", y_cerv + L["head"])):
        m, I = _segment(seg, mass_kg, L[seg])
        parts.append((m, np.array([0.0, top - cm[seg] * L[seg], 0.0]), I))
    sh = np.asarray(spec["torso_shoulder_centre"], float) * np.asarray(bodies["torso"].get("scale", [1, 1, 1]),
                                                                         float) * hr
    for side in (1.0, -1.0):
        y0 = sh[1]
        for seg in ("upper_arm", "forearm", "hand"):
            m, I = _segment(seg, mass_kg, L[seg])
            parts.append((m, np.array([sh[0], y0 - cm[seg] * L[seg], side * sh[2]]), I))
            y0 -= L[seg]
    M = sum(p[0] for p in parts)
    C = sum(p[0] * p[1] for p in parts) / M
    Itot = np.zeros((3, 3))
    for m, c, I in parts:
        d = c - C
        Itot += I + m * (d @ d * np.eye(3) - np.outer(d, d))
    out["torso"] = pack(M, C, Itot)

    # thigh (minus the patella), patella
    m_pat = _num(bodies["patella_r"]["mass"], None, "patella mass") * mass_kg / REFERENCE_MASS_KG
    knee = jloc("knee_r")
    m, I = _segment("thigh", mass_kg, L["thigh"])
    out["femur_r"] = pack(m - m_pat, cm["thigh"] * knee / np.linalg.norm(knee) * L["thigh"], I * (m - m_pat) / m)
    r_pat = 0.02 * hr
    out["patella_r"] = pack(m_pat, np.zeros(3), np.eye(3) * 0.4 * m_pat * r_pat ** 2)
    # shank: knee to ankle
    ankle = jloc("ankle_r")
    m, I = _segment("shank", mass_kg, L["shank"])
    out["tibia_r"] = pack(m, cm["shank"] * ankle / np.linalg.norm(ankle) * L["shank"], I)
    # foot: talus / calcaneus / toes
    m_foot, I_foot = _segment("foot", mass_kg, L["foot"])
    I_foot = np.diag([I_foot[1, 1], I_foot[0, 0], I_foot[2, 2]])   # foot's long axis is x
    shares = {"talus_r": 0.1, "calcn_r": 1.25, "toes_r": 0.2166}
    tot = sum(shares.values())
    heel = np.asarray(spec["markers"]["R.Heel"][1:], float) * np.asarray(bodies["calcn_r"]["scale"], float) * hr
    toe = np.asarray(spec["markers"]["R.Toe"][1:], float) * np.asarray(bodies["calcn_r"]["scale"], float) * hr
    m_t = m_foot * shares["talus_r"] / tot
    out["talus_r"] = pack(m_t, np.zeros(3), np.eye(3) * 0.4 * m_t * (0.025 * hr) ** 2)
    k = shares["calcn_r"] / tot
    out["calcn_r"] = pack(m_foot * k, heel + cm["foot"] * (toe - heel), I_foot * k)
    k = shares["toes_r"] / tot
    toes_cm = np.asarray(spec["bodies"]["toes_r"]["mass_center"], float) * hr
    out["toes_r"] = pack(m_foot * k, toes_cm, I_foot * k)
    return out


# ---------------------------------------------------------------------------------------------
# summary and sources
# ---------------------------------------------------------------------------------------------


def generic_model_sources(path=None) -> dict[str, str]:
    """The references of the generic model (key -> full citation), as listed in the YAML file."""
    return {str(k): str(v) for k, v in load_generic_spec(path)["references"].items()}


def generic_model_summary(model: OsimModel | None = None, path=None) -> dict:
    """Counts, total mass, segment lengths, and per muscle / ligament bundle the source keys."""
    spec = load_generic_spec(path)
    model = model if model is not None else load_generic_model(path)
    poses = body_transforms(model)
    lengths = {}
    for side in ("r", "l"):
        hip, knee, ankle = (poses[f"femur_{side}"], poses[f"tibia_{side}"], poses[f"talus_{side}"])
        lengths[f"thigh_{side}_m"] = float(np.linalg.norm(knee[:3, 3] - hip[:3, 3]))
        lengths[f"shank_{side}_m"] = float(np.linalg.norm(ankle[:3, 3] - knee[:3, 3]))
    out = model.summary()
    out.update({
        "total_mass_kg": float(sum(b.mass for b in model.bodies.values())),
        "reference_subject": dict(spec["reference_subject"]),
        "source_geometry": dict(spec["source_geometry"]),
        "segment_lengths": lengths,
        "muscle_sources": {n: str(mu.get("source", "")) for n, mu in spec["muscles"].items()},
        "ligament_bundles": dict(Counter(str(l.get("bundle", n)) for n, l in spec["ligaments"].items())),
        "ligament_sources": {n: str(l.get("source", "")) for n, l in spec["ligaments"].items()},
        "couplers": [c.dependent for c in model.constraints],
        "sources": {str(k): str(v) for k, v in spec["references"].items()},
    })
    return out


# ---------------------------------------------------------------------------------------------
# writing an OpenSim 4 .osim
# ---------------------------------------------------------------------------------------------


def _fmt(values) -> str:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    return " ".join(repr(float(v)) for v in arr)


def _sub(parent: ET.Element, tag: str, text=None, **attrib) -> ET.Element:
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = text if isinstance(text, str) else _fmt(text)
    return el


def _bool(v) -> str:
    return "true" if v else "false"


def _function_xml(parent: ET.Element, func: Function):
    if isinstance(func, Constant):
        _sub(_sub(parent, "Constant"), "value", _fmt(func.value))
    elif isinstance(func, LinearFunction):
        _sub(_sub(parent, "LinearFunction"), "coefficients", _fmt([func.slope, func.intercept]))
    elif isinstance(func, PolynomialFunction):
        _sub(_sub(parent, "PolynomialFunction"), "coefficients", _fmt(func.coefficients))
    elif isinstance(func, (SimmSpline, PiecewiseLinearFunction, PiecewiseConstantFunction)):
        el = _sub(parent, func.type_name)
        _sub(el, "x", _fmt(func.x))
        _sub(el, "y", _fmt(func.y))
    elif isinstance(func, MultiplierFunction):
        el = _sub(parent, "MultiplierFunction")
        _function_xml(_sub(el, "function"), func.function)
        _sub(el, "scale", _fmt(func.scale))
    elif isinstance(func, Sine):
        el = _sub(parent, "Sine")
        for k in ("amplitude", "omega", "phase", "offset"):
            _sub(el, k, _fmt(getattr(func, k)))
    else:
        raise _err(None, "function", "a function type write_osim can write", getattr(func, "type_name", func))


def _frame_xml(parent: ET.Element, name: str, socket_parent: str, T: np.ndarray):
    el = _sub(parent, "PhysicalOffsetFrame", name=name)
    _sub(el, "socket_parent", socket_parent)
    _sub(el, "translation", _fmt(T[:3, 3]))
    _sub(el, "orientation", _fmt(_euler_xyz(T[:3, :3])))


def _body_path(model: OsimModel, body: str) -> str:
    return "/ground" if body == model.ground.name else f"/bodyset/{body}"


def _geometry_path_xml(parent: ET.Element, model: OsimModel, gp: GeometryPath):
    geo = _sub(parent, "GeometryPath", name="geometrypath")
    objs = _sub(_sub(geo, "PathPointSet"), "objects")
    for p in gp.points:
        if p.type == "MovingPathPoint":
            if not np.allclose(p.frame_in_body, np.eye(4)):
                raise _err(None, f"path point {p.name}", "a MovingPathPoint in a body frame", p.frame)
            el = _sub(objs, "MovingPathPoint", name=p.name)
            _sub(el, "socket_parent_frame", _body_path(model, p.body))
            _sub(el, "location", _fmt(p.location))
            for k, axis in enumerate("xyz"):
                coord = p.moving_coordinates[k]
                if coord:
                    _sub(el, f"socket_{axis}_coordinate",
                         f"/jointset/{model.coordinates[coord].joint}/{coord}")
                _function_xml(_sub(el, f"{axis}_location"), p.location_functions[k])
            continue
        loc = p.frame_in_body[:3, :3] @ p.location + p.frame_in_body[:3, 3]
        el = _sub(objs, p.type, name=p.name)
        _sub(el, "socket_parent_frame", _body_path(model, p.body))
        _sub(el, "location", _fmt(loc))
        if p.type == "ConditionalPathPoint":
            _sub(el, "socket_coordinate", f"/jointset/{model.coordinates[p.coordinate].joint}/{p.coordinate}")
            _sub(el, "range", _fmt(p.range))
    wobjs = _sub(_sub(geo, "PathWrapSet"), "objects")
    for w in gp.wraps:
        el = _sub(wobjs, "PathWrap", name=w.name or f"{w.wrap_object}_wrap")
        _sub(el, "wrap_object", w.wrap_object)
        _sub(el, "method", w.method)
        _sub(el, "range", " ".join(str(int(v)) for v in w.range))


def _prop_text(v) -> str | None:
    if isinstance(v, (bool, np.bool_)):
        return _bool(v)
    if isinstance(v, (int, float, np.floating, np.integer)):
        return _fmt(v)
    if isinstance(v, np.ndarray):
        return _fmt(v)
    if isinstance(v, str):
        return v
    return None


def write_osim(model_or_yaml=None, path=None, **load_kwargs) -> Path:
    """Write an OpenSim 4 ``.osim`` of a model (or of a generic-model YAML file, loaded first).

    ``model_or_yaml``: an :class:`~kneeflow.ms.osim.OsimModel`, a path to a generic-model YAML
    file, or ``None`` for the packaged generic model (``load_kwargs`` go to
    :func:`load_generic_model`). Written: bodies (mass, centre of mass, inertia, attached meshes,
    wrap objects), ``CustomJoint``\\ s with ``PhysicalOffsetFrame``\\ s and ``SpatialTransform``,
    coordinates, ``CoordinateCouplerConstraint``\\ s, markers, muscles (``PathPointSet`` with
    PathPoint / ConditionalPathPoint / MovingPathPoint, ``PathWrapSet``),
    ``Blankevoort1991Ligament``\\ s and simple force records; a joint without coordinates becomes
    a ``WeldJoint``. Offset frames are written flattened onto their base body. Not written:
    OpenSim-JAM contact meshes and contact forces, stock contact geometry. The file is written to a
    temporary name and renamed. Returns the path. Checked with OpenSim 4.6: the generic model (and
    DM.osim, lenhart2015.osim re-written) load, and body poses, markers and path lengths agree.
    """
    if path is None:
        raise _err(None, "path", "the output .osim path", "None")
    if isinstance(model_or_yaml, OsimModel):
        model = model_or_yaml
    else:
        model = load_generic_model(model_or_yaml, **load_kwargs)
    path = Path(path)

    doc = ET.Element("OpenSimDocument", Version="40000")
    root = _sub(doc, "Model", name=model.name)
    if not isinstance(model_or_yaml, OsimModel) or model.path.endswith((".yaml", ".yml")):
        try:
            spec = load_generic_spec(model.path if model.path.endswith((".yaml", ".yml")) else None)
            _sub(root, "credits", "kneeflow generic lower-limb model; see generic_lower_limb.yaml for every "
                 "value and its source")
            _sub(root, "publications", "; ".join(str(v) for v in spec["references"].values()))
        except InputError:
            pass
    _sub(root, "gravity", _fmt(model.gravity))
    _sub(root, "length_units", "meters")
    _sub(root, "force_units", "N")
    ground = _sub(root, "Ground", name=model.ground.name)

    def wraps_xml(owner_el: ET.Element, body: str):
        ws = [w for w in model.wrap_objects.values() if w.body == body]
        if not ws:
            return
        objs = _sub(_sub(owner_el, "WrapObjectSet", name="wrapobjectset"), "objects")
        for w in ws:
            el = _sub(objs, w.type, name=w.name)
            _sub(el, "active", _bool(w.active))
            _sub(el, "xyz_body_rotation", _fmt(_euler_xyz(w.transform[:3, :3])))
            _sub(el, "translation", _fmt(w.transform[:3, 3]))
            _sub(el, "quadrant", w.quadrant)
            d = w.dimensions
            if w.type in ("WrapCylinder", "WrapCylinderObst"):
                _sub(el, "radius", _fmt(d["radius"]))
                _sub(el, "length", _fmt(d["length"]))
            elif w.type in ("WrapSphere", "WrapSphereObst"):
                _sub(el, "radius", _fmt(d["radius"]))
            elif w.type == "WrapEllipsoid":
                _sub(el, "dimensions", _fmt(d["radii"]))
            elif w.type == "WrapTorus":
                _sub(el, "inner_radius", _fmt(d["inner_radius"]))
                _sub(el, "outer_radius", _fmt(d["outer_radius"]))

    def geometry_xml(owner_el: ET.Element, b: Body):
        meshes = [g for g in b.geometry if g.mesh_file and model.frame(g.frame).parent is None]
        if not meshes:
            return
        att = _sub(owner_el, "attached_geometry")
        for g in meshes:
            el = _sub(att, "Mesh", name=g.name)
            _sub(el, "socket_frame", "..")
            _sub(el, "scale_factors", _fmt(g.scale_factors))
            _sub(el, "mesh_file", g.mesh_file)

    geometry_xml(ground, model.ground)
    wraps_xml(ground, model.ground.name)

    bodyset = _sub(_sub(root, "BodySet", name="bodyset"), "objects")
    for b in model.bodies.values():
        el = _sub(bodyset, "Body", name=b.name)
        geometry_xml(el, b)
        wraps_xml(el, b.name)
        _sub(el, "mass", _fmt(b.mass))
        _sub(el, "mass_center", _fmt(b.mass_center))
        I = b.inertia
        _sub(el, "inertia", _fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))

    jointset = _sub(_sub(root, "JointSet", name="jointset"), "objects")
    for jname in model.joint_order:
        j = model.joints[jname]
        if j.reversed:
            raise _err(None, f"joint {jname}", "joints whose parent is nearer to ground", "a reversed joint")
        weld = not j.coordinates            # OpenSim needs a WeldJoint, not a CustomJoint without coordinates
        parent_T = j.parent_offset
        if weld:
            parent_T = j.parent_offset @ joint_transform(j, {}, 1)[0]
        el = _sub(jointset, "WeldJoint" if weld else "CustomJoint", name=jname)
        frames = []
        socket = {}
        for key, fpath, body, T in (("parent", j.parent_frame, j.parent_body, parent_T),
                                    ("child", j.child_frame, j.child_body, j.child_offset)):
            if np.allclose(T, np.eye(4), atol=0, rtol=0) and model.frame(fpath).parent is None:
                socket[key] = _body_path(model, body)
            else:
                name = model.frame(fpath).name if fpath in model.frames else f"{body}_offset"
                if any(name == f[0] for f in frames):
                    name = f"{name}_{key}"
                frames.append((name, _body_path(model, body), T))
                socket[key] = name
        _sub(el, "socket_parent_frame", socket["parent"])
        _sub(el, "socket_child_frame", socket["child"])
        coords = _sub(el, "coordinates") if not weld else None
        for cname in j.coordinates:
            c = model.coordinates[cname]
            ce = _sub(coords, "Coordinate", name=cname)
            _sub(ce, "default_value", _fmt(c.default_value))
            _sub(ce, "default_speed_value", _fmt(c.default_speed_value))
            _sub(ce, "range", _fmt(c.range))
            _sub(ce, "clamped", _bool(c.clamped))
            _sub(ce, "locked", _bool(c.locked))
            _sub(ce, "prescribed", _bool(c.prescribed))
            _sub(ce, "is_free_to_satisfy_constraints", _bool(c.is_free_to_satisfy_constraints))
        if frames:
            fr = _sub(el, "frames")
            for name, parent, T in frames:
                _frame_xml(fr, name, parent, T)
        if weld:
            continue
        st = _sub(el, "SpatialTransform")
        for ax in j.axes:
            ta = _sub(st, "TransformAxis", name=ax.name)
            _sub(ta, "coordinates", " ".join(ax.coordinates))
            _sub(ta, "axis", _fmt(ax.axis))
            _function_xml(_sub(ta, "function"), ax.function)

    if model.constraints:
        cset = _sub(_sub(root, "ConstraintSet", name="constraintset"), "objects")
        for c in model.constraints:
            el = _sub(cset, "CoordinateCouplerConstraint", name=c.name)
            _sub(el, "isEnforced", _bool(c.enforced))
            _function_xml(_sub(el, "coupled_coordinates_function"), c.function)
            _sub(el, "independent_coordinate_names", " ".join(c.independent))
            _sub(el, "dependent_coordinate_name", c.dependent)
            _sub(el, "scale_factor", _fmt(c.scale_factor))

    fset = _sub(_sub(root, "ForceSet", name="forceset"), "objects")
    skip_props = {"max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
                  "pennation_angle_at_optimal", "max_contraction_velocity"}
    for mu in model.muscles.values():
        el = _sub(fset, mu.type, name=mu.name)
        _sub(el, "appliesForce", _bool(mu.applies_force))
        _geometry_path_xml(el, model, mu.path)
        _sub(el, "max_isometric_force", _fmt(mu.max_isometric_force))
        _sub(el, "optimal_fiber_length", _fmt(mu.optimal_fiber_length))
        _sub(el, "tendon_slack_length", _fmt(mu.tendon_slack_length))
        _sub(el, "pennation_angle_at_optimal", _fmt(mu.pennation_angle_at_optimal))
        _sub(el, "max_contraction_velocity", _fmt(mu.max_contraction_velocity))
        for k, v in mu.properties.items():
            text = _prop_text(v)
            if text is not None and k not in skip_props:
                _sub(el, k, text)
        for curve, params in mu.curves.items():
            ce = _sub(el, curve, name=f"{mu.name}_{curve}")
            for k, v in params.items():
                text = _prop_text(v)
                if text is not None:
                    _sub(ce, k, text)
    for lig in model.ligaments.values():
        el = _sub(fset, "Blankevoort1991Ligament", name=lig.name)
        _sub(el, "appliesForce", _bool(lig.applies_force))
        _geometry_path_xml(el, model, lig.path)
        _sub(el, "linear_stiffness", _fmt(lig.linear_stiffness))
        _sub(el, "transition_strain", _fmt(lig.transition_strain))
        _sub(el, "damping_coefficient", _fmt(lig.damping))
        _sub(el, "slack_length", _fmt(lig.slack_length))
    for f in model.forces.values():
        el = _sub(fset, f.type, name=f.name)
        for k, v in f.properties.items():
            text = _prop_text(v)
            if text is not None:
                _sub(el, k, text)

    mset = _sub(_sub(root, "MarkerSet", name="markerset"), "objects")
    for mk in model.markers.values():
        el = _sub(mset, "Marker", name=mk.name)
        _sub(el, "socket_parent_frame", _body_path(model, mk.body))
        _sub(el, "location", _fmt(mk.location_in_body))
        _sub(el, "fixed", _bool(mk.fixed))

    ET.indent(doc, space="\t")
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(doc).write(tmp, encoding="UTF-8", xml_declaration=True)
    os.replace(tmp, path)
    return path
