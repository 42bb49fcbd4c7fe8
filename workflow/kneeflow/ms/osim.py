"""Read an OpenSim 4.x ``.osim`` model into plain dataclasses (SI units, angles in radians).

``parse_osim(path)`` returns an :class:`OsimModel`: bodies and their geometry, every
``PhysicalOffsetFrame`` resolved to (base body, 4x4 offset), joints as six-axis spatial transforms,
coordinates, coordinate-coupler constraints, markers, muscles and ligaments with their geometry
paths, wrap surfaces, the OpenSim-JAM contact meshes and contact forces (as metadata), and simple
force records (actuators, springs). Forward kinematics on the result is in
:mod:`kneeflow.ms.kinematics`.

Conventions reproduced from OpenSim 4.x:

* Socket paths (``socket_parent_frame`` etc.) are resolved relative to the component that owns the
  socket (``..`` is that component's owner), absolute paths from the model root; a bare name that
  matches no path falls back to the unique frame of that name.
* Orientations (``orientation``, ``xyz_body_rotation``) are body-fixed X-Y-Z Euler angles:
  R = Rx(a) Ry(b) Rz(c).
* Every joint becomes six :class:`TransformAxis` (three rotations, three translations), the
  semantics of ``CustomJoint``/``SpatialTransform``: X_FM = (R1 R2 R3, sum_i f_i(q) t_i), where
  R_i is the rotation by f_i(q) about the i-th (normalised) rotation axis, so axis 2 is expressed
  in the frame rotated by R1 and so on, while translations are along the axes of the parent
  frame F. Pin (z), Slider (x), Universal (x, y), Ball/Gimbal (x, y, z body-fixed), Free
  (x, y, z body-fixed + translation in F), Planar (z; x, y) and Weld map onto the same form.
* ``<defaults>`` entries supply properties an object of that type leaves out.
* Coordinate motion types follow ``CustomJoint::constructCoordinates``.

Anything under ``ForceSet``, ``ConstraintSet``, ``ComponentSet``/``components`` or
``ContactGeometrySet`` of a type not handled here (and any function type
:mod:`kneeflow.ms.functions` cannot evaluate) is collected; at the end one :class:`InputError`
lists them all, unless ``skip_unsupported=True`` (CLI ``--skip-unsupported``), in which case they
are recorded in ``model.skipped``.
"""

from __future__ import annotations

import math
import posixpath
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .functions import (Constant, Function, LinearFunction, UnsupportedFunction, function_from_xml,
                        parse_numbers, unit_slope)

__all__ = [
    "OsimModel", "Body", "Frame", "Geometry", "Joint", "TransformAxis", "Coordinate",
    "CoordinateCoupler", "Marker", "PathPoint", "PathWrap", "GeometryPath", "Muscle", "Ligament",
    "WrapObject", "ContactMesh", "ContactGeometry", "ArticularContactForce", "ForceRecord",
    "parse_osim", "parse_marker_set", "parse_force_set", "euler_xyz_matrix", "offset_matrix",
    "MUSCLE_TYPES", "SIMPLE_FORCE_TYPES",
]

# ---------------------------------------------------------------------------------------------
# small geometry helpers
# ---------------------------------------------------------------------------------------------


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_xyz_matrix(angles) -> np.ndarray:
    """Body-fixed X-Y-Z rotation (OpenSim ``orientation``): R = Rx(a) Ry(b) Rz(c)."""
    a, b, c = (float(v) for v in angles)
    return _rx(a) @ _ry(b) @ _rz(c)


def offset_matrix(translation, orientation) -> np.ndarray:
    """4x4 transform of a frame offset by ``translation`` and body-fixed XYZ ``orientation``."""
    out = np.eye(4)
    out[:3, :3] = euler_xyz_matrix(orientation)
    out[:3, 3] = np.asarray(translation, dtype=float)
    return out


# ---------------------------------------------------------------------------------------------
# dataclasses
# ---------------------------------------------------------------------------------------------


#: a model's bodies weigh more than this in all (kg) only when written in grams, or by mistake
MAX_MODEL_MASS_KG = 1000.0

@dataclass
class Geometry:
    """Geometry attached to a frame (``Mesh`` with a file, or an analytic shape)."""

    name: str
    type: str
    frame: str                      # path of the frame it is attached to
    body: str                       # base body of that frame
    mesh_file: str | None
    scale_factors: np.ndarray
    properties: dict = field(default_factory=dict)


@dataclass
class Frame:
    """A physical frame: a body (``parent`` None) or a ``PhysicalOffsetFrame``.

    ``offset`` is the 4x4 pose in ``parent``; ``transform`` the pose in the base ``body``.
    """

    name: str
    path: str
    body: str
    transform: np.ndarray
    parent: str | None = None
    offset: np.ndarray = field(default_factory=lambda: np.eye(4))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    orientation: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Body:
    name: str
    path: str
    mass: float
    mass_center: np.ndarray
    inertia: np.ndarray             # 3x3 about the mass centre, in the body frame
    geometry: list[Geometry] = field(default_factory=list)


@dataclass
class TransformAxis:
    name: str
    coordinates: tuple[str, ...]
    axis: np.ndarray                # unit vector
    function: Function
    rotation: bool


@dataclass
class Coordinate:
    name: str
    joint: str
    default_value: float
    range: np.ndarray
    clamped: bool
    locked: bool
    prescribed: bool
    motion_type: str                # "rotational" | "translational" | "coupled"
    default_speed_value: float = 0.0
    is_free_to_satisfy_constraints: bool = False


@dataclass
class Joint:
    name: str
    type: str
    parent_frame: str               # frame paths
    child_frame: str
    parent_body: str
    child_body: str
    parent_offset: np.ndarray       # 4x4 of the parent frame in the parent body (X_PF)
    child_offset: np.ndarray        # 4x4 of the child frame in the child body (X_BM)
    coordinates: list[str]
    axes: list[TransformAxis]       # six: rotation1..3, translation1..3
    reversed: bool = False          # True when the child body is the one nearer to ground


@dataclass
class CoordinateCoupler:
    """``CoordinateCouplerConstraint``: dependent = scale_factor * f(independent...)."""

    name: str
    independent: list[str]
    dependent: str
    function: Function
    scale_factor: float = 1.0
    enforced: bool = True


@dataclass
class Marker:
    name: str
    frame: str
    body: str
    location: np.ndarray            # in ``frame``
    location_in_body: np.ndarray    # in ``body``
    fixed: bool = False


@dataclass
class PathPoint:
    """A geometry-path point. ``type`` is PathPoint, ConditionalPathPoint or MovingPathPoint.

    ConditionalPathPoint: active while ``coordinate`` is within ``range`` (+-1e-5, as OpenSim).
    MovingPathPoint: location = (fx(qx), fy(qy), fz(qz)) with ``moving_coordinates`` (qx, qy, qz)
    and ``location_functions`` (fx, fy, fz); ``location`` is then unused.
    """

    name: str
    type: str
    frame: str
    body: str
    location: np.ndarray
    frame_in_body: np.ndarray = field(default_factory=lambda: np.eye(4))
    coordinate: str | None = None
    range: np.ndarray | None = None
    moving_coordinates: tuple[str | None, str | None, str | None] | None = None
    location_functions: tuple[Function, Function, Function] | None = None


@dataclass
class PathWrap:
    wrap_object: str
    method: str
    range: tuple[int, int] = (-1, -1)
    name: str = ""


@dataclass
class GeometryPath:
    points: list[PathPoint]
    wraps: list[PathWrap]


@dataclass
class Muscle:
    name: str
    type: str
    max_isometric_force: float
    optimal_fiber_length: float
    tendon_slack_length: float
    pennation_angle_at_optimal: float
    max_contraction_velocity: float
    path: GeometryPath
    curves: dict = field(default_factory=dict)       # curve name -> {parameter: value}
    properties: dict = field(default_factory=dict)   # other muscle parameters
    applies_force: bool = True


@dataclass
class Ligament:
    """``Blankevoort1991Ligament`` (OpenSim-JAM)."""

    name: str
    linear_stiffness: float
    slack_length: float
    transition_strain: float
    damping: float
    path: GeometryPath
    applies_force: bool = True


@dataclass
class WrapObject:
    """A wrap surface fixed to ``frame``; ``transform`` is its pose in the base ``body``.

    ``dimensions``: WrapEllipsoid {radii}, WrapCylinder {radius, length}, WrapSphere {radius},
    WrapTorus {inner_radius, outer_radius}.
    """

    name: str
    type: str
    frame: str
    body: str
    xyz_body_rotation: np.ndarray
    translation: np.ndarray
    quadrant: str
    active: bool
    dimensions: dict
    transform: np.ndarray


@dataclass
class ContactMesh:
    """``Smith2018ContactMesh`` metadata; ``transform`` is the mesh frame in the base ``body``."""

    name: str
    mesh_file: str
    frame: str
    body: str
    transform: np.ndarray
    elastic_modulus: float
    poissons_ratio: float
    thickness: float
    use_variable_thickness: bool = False
    mesh_back_file: str | None = None
    min_thickness: float | None = None
    max_thickness: float | None = None
    scale_frame: str | None = None
    scale_factors: np.ndarray = field(default_factory=lambda: np.ones(3))


@dataclass
class ContactGeometry:
    """Stock OpenSim contact geometry (ContactSphere, ContactHalfSpace, ContactMesh, ...)."""

    name: str
    type: str
    frame: str
    body: str
    transform: np.ndarray
    properties: dict = field(default_factory=dict)


@dataclass
class ArticularContactForce:
    """``Smith2018ArticularContactForce`` metadata (elastic-foundation contact of two meshes)."""

    name: str
    casting_mesh: str
    target_mesh: str
    min_proximity: float | None = None
    max_proximity: float | None = None
    elastic_foundation_formulation: str | None = None
    use_lumped_contact_model: bool | None = None
    applies_force: bool = True


@dataclass
class ForceRecord:
    """A simple force element kept as its properties (actuators, springs, expression forces)."""

    name: str
    type: str
    properties: dict = field(default_factory=dict)


@dataclass
class OsimModel:
    name: str
    path: str
    gravity: np.ndarray
    ground: Body
    bodies: dict[str, Body]
    frames: dict[str, Frame]                      # by path, bodies and ground included
    joints: dict[str, Joint]
    coordinates: dict[str, Coordinate]
    constraints: list[CoordinateCoupler]
    markers: dict[str, Marker]
    muscles: dict[str, Muscle]
    ligaments: dict[str, Ligament]
    wrap_objects: dict[str, WrapObject]
    contact_meshes: dict[str, ContactMesh]
    contact_geometry: dict[str, ContactGeometry]
    contact_forces: dict[str, ArticularContactForce]
    forces: dict[str, ForceRecord]                # actuators, springs, other simple forces
    joint_order: list[str]                        # joints from ground outwards
    skipped: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)   # controllers, probes (no mechanics)
    warnings: list[str] = field(default_factory=list)
    scaling: dict | None = None                   # set by ms.scaling.scale_model (scale factors, offsets)

    @property
    def coordinate_names(self) -> list[str]:
        return list(self.coordinates)

    @property
    def body_names(self) -> list[str]:
        return list(self.bodies)

    def frame(self, path_or_name: str) -> Frame:
        """A frame by path, body name, or unique frame name."""
        if path_or_name in self.frames:
            return self.frames[path_or_name]
        if path_or_name in self.bodies:
            return self.frames[self.bodies[path_or_name].path]
        if path_or_name == self.ground.name:
            return self.frames[self.ground.path]
        hits = [f for f in self.frames.values() if f.name == path_or_name]
        if len(hits) == 1:
            return hits[0]
        raise KeyError(f"no frame {path_or_name!r} in model {self.name}"
                       + (" (ambiguous name)" if hits else ""))

    def summary(self) -> dict:
        """Counts for QC."""
        return {
            "model": self.name,
            "bodies": len(self.bodies),
            "joints": len(self.joints),
            "joints_by_type": dict(Counter(j.type for j in self.joints.values())),
            "coordinates": len(self.coordinates),
            "coordinates_by_motion_type": dict(Counter(c.motion_type for c in self.coordinates.values())),
            "coordinate_couplers": len(self.constraints),
            "muscles": len(self.muscles),
            "muscles_by_type": dict(Counter(m.type for m in self.muscles.values())),
            "ligaments": len(self.ligaments),
            "wrap_objects": len(self.wrap_objects),
            "wrap_objects_by_type": dict(Counter(w.type for w in self.wrap_objects.values())),
            "markers": len(self.markers),
            "contact_meshes": len(self.contact_meshes),
            "contact_forces": len(self.contact_forces),
            "other_contact_geometry": len(self.contact_geometry),
            "other_forces": len(self.forces),
            "other_forces_by_type": dict(Counter(f.type for f in self.forces.values())),
            "offset_frames": sum(1 for f in self.frames.values() if f.parent is not None),
            "meshes": sum(1 for b in [self.ground, *self.bodies.values()] for g in b.geometry
                          if g.mesh_file),
            "skipped": list(self.skipped),
        }


MUSCLE_TYPES = ("Millard2012EquilibriumMuscle", "Millard2012AccelerationMuscle", "Thelen2003Muscle",
                "DeGrooteFregly2016Muscle")
SIMPLE_FORCE_TYPES = ("CoordinateActuator", "ActivationCoordinateActuator", "PointActuator",
                      "TorqueActuator", "ExpressionBasedCoordinateForce", "SpringGeneralizedForce",
                      "CoordinateLimitForce")
_GEOMETRY_TYPES = ("Mesh", "Sphere", "Cylinder", "Brick", "Ellipsoid", "Cone", "Torus", "Arrow", "Line",
                   "LineGeometry", "FrameGeometry")
_WRAP_TYPES = ("WrapEllipsoid", "WrapCylinder", "WrapSphere", "WrapTorus", "WrapCylinderObst",
               "WrapDoubleCylinderObst", "WrapSphereObst")
_CONTACT_GEOMETRY_TYPES = ("ContactSphere", "ContactHalfSpace", "ContactMesh", "ContactEllipsoid",
                           "ContactCylinder")

# OpenSim 4.x defaults for the parameters a file may omit (metadata; the curves' optional
# parameters that OpenSim computes when absent are left out).
_MUSCLE_DEFAULTS = {
    "Millard2012EquilibriumMuscle": {
        "max_contraction_velocity": 10.0, "activation_time_constant": 0.01,
        "deactivation_time_constant": 0.04, "minimum_activation": 0.01, "fiber_damping": 0.1,
        "default_activation": 0.05, "ignore_tendon_compliance": False,
        "ignore_activation_dynamics": False, "maximum_pennation_angle": math.acos(0.1),
    },
    "Millard2012AccelerationMuscle": {"max_contraction_velocity": 10.0},
    "Thelen2003Muscle": {
        "max_contraction_velocity": 10.0, "FmaxTendonStrain": 0.04, "FmaxMuscleStrain": 0.6,
        "KshapeActive": 0.45, "KshapePassive": 5.0, "Af": 0.25, "Flen": 1.4,
        "fv_linear_extrap_threshold": 0.95, "activation_time_constant": 0.015,
        "deactivation_time_constant": 0.05, "minimum_activation": 0.01,
        "maximum_pennation_angle": math.acos(0.1),
    },
    "DeGrooteFregly2016Muscle": {
        "max_contraction_velocity": 10.0, "activation_time_constant": 0.015,
        "deactivation_time_constant": 0.060, "tendon_strain_at_one_norm_force": 0.049,
        "passive_fiber_strain_at_one_norm_force": 0.6, "active_force_width_scale": 1.0,
        "fiber_damping": 0.0, "ignore_passive_fiber_force": False,
    },
}
_CURVE_DEFAULTS = {
    "ActiveForceLengthCurve": {"min_norm_active_fiber_length": 0.47 - 0.0259,
                               "transition_norm_fiber_length": 0.73,
                               "max_norm_active_fiber_length": 1.8123,
                               "shallow_ascending_slope": 0.8616, "minimum_value": 0.1},
    "ForceVelocityCurve": {"concentric_slope_at_vmax": 0.0, "concentric_slope_near_vmax": 0.25,
                           "isometric_slope": 5.0, "eccentric_slope_at_vmax": 0.0,
                           "eccentric_slope_near_vmax": 0.15,
                           "max_eccentric_velocity_force_multiplier": 1.4,
                           "concentric_curviness": 0.6, "eccentric_curviness": 0.9},
    "FiberForceLengthCurve": {"strain_at_zero_force": 0.0, "strain_at_one_norm_force": 0.7},
    "TendonForceLengthCurve": {"strain_at_one_norm_force": 0.049},
}
_LIGAMENT_DEFAULTS = {"transition_strain": 0.06, "damping_coefficient": 0.003}

# Property tags that carry no mechanics and are skipped when collecting generic properties.
_COSMETIC = {"Appearance", "FrameGeometry", "attached_geometry", "components", "groups", "visible"}


# ---------------------------------------------------------------------------------------------
# the reader
# ---------------------------------------------------------------------------------------------


def _norm_path(path: str) -> str:
    out = posixpath.normpath(path)
    if out.startswith("//"):
        out = out[1:]
    return out


class _Reader:
    def __init__(self, path: Path, skip_unsupported: bool):
        self.path = path
        self.skip = skip_unsupported
        self.unsupported: list[str] = []
        self.ignored: list[str] = []
        self.warnings: list[str] = []
        self.defaults: dict[str, ET.Element] = {}
        # frame path -> (name, parent reference, owner path for resolution, translation, orientation)
        self.offset_specs: dict[str, tuple] = {}
        self.base_frames: dict[str, str] = {}          # path -> body name (bodies and ground)
        self.frames: dict[str, Frame] = {}
        self._resolving: set[str] = set()
        self.pending_geometry: list[tuple] = []         # (elem, owner frame path)
        self.pending_wraps: list[tuple] = []            # (elem, owner frame path)

    # ---- errors and unsupported ---------------------------------------------------------------
    def error(self, field_: str, expected: str, found=None) -> InputError:
        return InputError(self.path, field_, expected, None if found is None else str(found))

    def unsupported_element(self, elem: ET.Element, where: str = ""):
        label = f"{elem.tag} '{elem.get('name', '')}'"
        if where:
            label += f" ({where})"
        self.unsupported.append(label)

    # ---- property helpers ---------------------------------------------------------------------
    def merged(self, elem: ET.Element) -> ET.Element:
        """``elem`` with the properties it omits taken from the model's ``<defaults>`` entry."""
        default = self.defaults.get(elem.tag)
        if default is None:
            return elem
        have = {child.tag for child in elem}
        missing = [child for child in default if child.tag not in have]
        if not missing:
            return elem
        out = ET.Element(elem.tag, elem.attrib)
        out.extend(list(elem))
        out.extend(missing)
        return out

    def text(self, elem: ET.Element, tag: str, default: str | None = None) -> str | None:
        child = elem.find(tag)
        if child is None:
            return default
        return (child.text or "").strip()

    def numbers(self, elem, tag, where, n=None, default=None) -> np.ndarray:
        raw = self.text(elem, tag)
        if raw is None:
            if default is None:
                raise self.error(f"{where}/{tag}", f"{n or 'some'} number(s)", "nothing (element missing)")
            return np.array(default, dtype=float)
        try:
            values = parse_numbers(raw)
        except ValueError:
            raise self.error(f"{where}/{tag}", f"{n or 'some'} number(s)", repr(raw[:60])) from None
        if n is not None and values.size != n:
            raise self.error(f"{where}/{tag}", f"{n} number(s)", f"{values.size}: {raw[:60]!r}")
        return values

    def number(self, elem, tag, where, default=None) -> float:
        if elem.find(tag) is None and default is not None:
            return float(default)
        return float(self.numbers(elem, tag, where, 1)[0])

    def optional_number(self, elem, tag, where) -> float | None:
        if elem.find(tag) is None:
            return None
        return self.number(elem, tag, where)

    def flag(self, elem, tag, where, default: bool) -> bool:
        raw = self.text(elem, tag)
        if raw is None or raw == "":
            return default
        low = raw.lower()
        if low in ("true", "1"):
            return True
        if low in ("false", "0"):
            return False
        raise self.error(f"{where}/{tag}", "true or false", repr(raw))

    def generic_properties(self, elem: ET.Element, where: str) -> dict:
        """Leaf properties of ``elem`` as numbers (scalars or arrays), booleans or strings."""
        props = {}
        for child in elem:
            if not isinstance(child.tag, str) or child.tag in _COSMETIC or len(child):
                continue
            raw = (child.text or "").strip()
            low = raw.lower()
            if low in ("true", "false"):
                props[child.tag] = low == "true"
                continue
            try:
                values = parse_numbers(raw)
            except ValueError:
                props[child.tag] = raw
                continue
            if values.size == 0:
                props[child.tag] = raw
            else:
                props[child.tag] = float(values[0]) if values.size == 1 else values
        return props

    def function(self, elem: ET.Element | None, where: str, default: Function | None = None) -> Function:
        if elem is None:
            if default is None:
                raise self.error(where, "a function element", "nothing")
            return default
        if elem.tag == "function":     # <function><T .../></function> wrapper
            kids = [k for k in elem if isinstance(k.tag, str)]
            if not kids:
                if default is None:
                    raise self.error(where, "a function element", "an empty <function>")
                return default
            elem = kids[0]
        try:
            return function_from_xml(elem, where)
        except UnsupportedFunction as exc:
            self.unsupported.append(f"{exc.type_name} '{exc.name}' ({where})")
            return _UnevaluableFunction(exc.type_name, where)
        except ValueError as exc:
            raise self.error(where, "a well-formed OpenSim function", str(exc)) from None

    @staticmethod
    def set_objects(parent: ET.Element | None) -> list[ET.Element]:
        """Objects of an OpenSim Set (``<objects>`` children) or of a component list."""
        if parent is None:
            return []
        objects = parent.find("objects")
        holder = objects if objects is not None else parent
        return [child for child in holder if isinstance(child.tag, str)]

    # ---- frames and paths ---------------------------------------------------------------------
    def add_base_frame(self, path: str, body: str):
        self.base_frames[path] = body
        self.frames[path] = Frame(name=body, path=path, body=body, transform=np.eye(4))

    def add_offset_frame(self, elem: ET.Element, owner_path: str):
        elem = self.merged(elem)
        name = elem.get("name", "")
        path = _norm_path(f"{owner_path}/{name}")
        parent_ref = self.text(elem, "socket_parent")
        if parent_ref is None:
            raise self.error(f"{path}/socket_parent", "the path of the parent frame", "nothing")
        translation = self.numbers(elem, "translation", path, 3, default=[0.0, 0.0, 0.0])
        orientation = self.numbers(elem, "orientation", path, 3, default=[0.0, 0.0, 0.0])
        if path in self.offset_specs or path in self.base_frames:
            raise self.error(path, "unique component names", f"a second component at {path}")
        self.offset_specs[path] = (name, parent_ref, path, translation, orientation)
        self.scan_components(elem, path)

    def scan_components(self, elem: ET.Element, owner_path: str):
        """Subcomponents of a frame-like component: offset frames, geometry, wrap objects."""
        comps = elem.find("components")
        for child in self.set_objects(comps) if comps is not None else []:
            if child.tag == "PhysicalOffsetFrame":
                self.add_offset_frame(child, owner_path)
            elif child.tag in _GEOMETRY_TYPES:
                self.pending_geometry.append((child, owner_path))
            elif child.tag in _WRAP_TYPES:
                self.pending_wraps.append((child, owner_path))
            else:
                self.unsupported_element(child, f"in {owner_path}/components")
        attached = elem.find("attached_geometry")
        for child in self.set_objects(attached) if attached is not None else []:
            if child.tag in _GEOMETRY_TYPES:
                self.pending_geometry.append((child, owner_path))
            else:
                self.unsupported_element(child, f"in {owner_path}/attached_geometry")
        wraps = elem.find("WrapObjectSet")
        for child in self.set_objects(wraps) if wraps is not None else []:
            if child.tag in _WRAP_TYPES:
                self.pending_wraps.append((child, owner_path))
            else:
                self.unsupported_element(child, f"in {owner_path}/WrapObjectSet")

    def lookup(self, owner_path: str, ref: str, field_: str) -> str:
        """Resolve a socket reference to a known frame path."""
        ref = (ref or "").strip()
        if not ref:
            raise self.error(field_, "a path to a frame", "an empty socket")
        candidate = _norm_path(ref if ref.startswith("/") else f"{owner_path}/{ref}")
        known = self.known_frame_paths()
        if candidate in known:
            return candidate
        # Legacy form: a bare name that is not a relative path names a unique frame.
        hits = []
        if "/" not in ref:
            hits = [p for p in known if p.rsplit("/", 1)[-1] == ref]
            if len(hits) == 1:
                return hits[0]
        raise self.error(field_, "the path of an existing frame (body, ground or offset frame)",
                         f"{ref!r}" + (" (ambiguous)" if hits else ""))

    def known_frame_paths(self):
        return self.base_frames.keys() | self.offset_specs.keys()

    def resolve_frame(self, path: str) -> Frame:
        if path in self.frames:
            return self.frames[path]
        if path in self._resolving:
            raise self.error(path, "an acyclic chain of offset frames", "a cycle")
        self._resolving.add(path)
        name, parent_ref, owner, translation, orientation = self.offset_specs[path]
        parent_path = self.lookup(owner, parent_ref, f"{path}/socket_parent")
        parent = self.resolve_frame(parent_path)
        offset = offset_matrix(translation, orientation)
        frame = Frame(name=name, path=path, body=parent.body, transform=parent.transform @ offset,
                      parent=parent_path, offset=offset, translation=translation, orientation=orientation)
        self.frames[path] = frame
        self._resolving.discard(path)
        return frame

    def frame_ref(self, owner_path: str, elem: ET.Element, tag: str, where: str, default=None) -> Frame:
        ref = self.text(elem, tag)
        if ref is None or ref == "":
            if default is None:
                raise self.error(f"{where}/{tag}", "the path of a frame", "nothing")
            ref = default
        return self.resolve_frame(self.lookup(owner_path, ref, f"{where}/{tag}"))

    # ---- top level ----------------------------------------------------------------------------
    def read(self) -> OsimModel:
        if not self.path.is_file():
            raise self.error("file", "an existing OpenSim .osim model file", "no such file")
        try:
            tree = ET.parse(self.path)
        except ET.ParseError as exc:
            raise self.error("XML", "well-formed XML", str(exc)) from None
        root = tree.getroot()
        if root.tag != "OpenSimDocument":
            raise self.error("root element", "<OpenSimDocument>", f"<{root.tag}>")
        version_raw = root.get("Version", "")
        try:
            version = int(version_raw)
        except ValueError:
            raise self.error("OpenSimDocument Version", "an integer version", repr(version_raw)) from None
        if version < 40000:
            raise self.error("OpenSimDocument Version",
                             "OpenSim 4.x format (Version >= 40000; open and save the model in OpenSim 4)",
                             version_raw)
        model = root.find("Model")
        if model is None:
            raise self.error("Model", "a <Model> element under <OpenSimDocument>", "none")
        model_name = model.get("name", self.path.stem)

        units = (self.text(model, "length_units") or "meters").lower()
        if units not in ("m", "meter", "meters", "metre", "metres"):
            raise self.error("length_units", "meters", units)
        gravity = self.numbers(model, "gravity", "/", 3, default=[0.0, -9.80665, 0.0])

        defaults = model.find("defaults")
        if defaults is not None:
            for child in defaults:
                if isinstance(child.tag, str):
                    self.defaults[child.tag] = child

        # ground
        ground_elem = model.find("Ground")
        ground_name = ground_elem.get("name", "ground") if ground_elem is not None else "ground"
        ground_path = f"/{ground_name}"
        self.add_base_frame(ground_path, ground_name)
        if ground_elem is not None:
            self.scan_components(ground_elem, ground_path)

        # bodies
        body_elems = []
        for elem in self.set_objects(model.find("BodySet")):
            if elem.tag != "Body":
                self.unsupported_element(elem, "BodySet")
                continue
            elem = self.merged(elem)
            name = elem.get("name", "")
            path = f"/bodyset/{name}"
            if path in self.base_frames:
                raise self.error(path, "unique body names", f"two bodies named {name!r}")
            self.add_base_frame(path, name)
            body_elems.append((elem, name, path))
        for elem, _, path in body_elems:
            self.scan_components(elem, path)

        # joints: first register their frames, then read them
        joint_elems = []
        for elem in self.set_objects(model.find("JointSet")):
            elem = self.merged(elem)
            jpath = f"/jointset/{elem.get('name', '')}"
            frames = elem.find("frames")
            for frame_elem in self.set_objects(frames) if frames is not None else []:
                if frame_elem.tag == "PhysicalOffsetFrame":
                    self.add_offset_frame(frame_elem, jpath)
                else:
                    self.unsupported_element(frame_elem, f"in {jpath}/frames")
            joint_elems.append((elem, jpath))

        # model-level components and ComponentSet
        component_set = model.find("ComponentSet")
        set_prefix = "/" + (component_set.get("name") or "miscmodelcomponents") if component_set is not None else ""
        for holder, prefix in ((model.find("components"), ""), (component_set, set_prefix)):
            for elem in self.set_objects(holder):
                if elem.tag == "PhysicalOffsetFrame":
                    self.add_offset_frame(elem, prefix)
                else:
                    self.unsupported_element(elem, "ComponentSet" if prefix else "components")

        # contact geometry frames are needed before forces reference them; read them now
        contact_meshes: dict[str, ContactMesh] = {}
        contact_geometry: dict[str, ContactGeometry] = {}
        contact_elems = self.set_objects(model.find("ContactGeometrySet"))

        # resolve every offset frame now (reports bad socket paths early)
        for path in list(self.offset_specs):
            self.resolve_frame(path)

        bodies = {}
        for elem, name, path in body_elems:
            inertia6 = self.numbers(elem, "inertia", path, 6, default=[0.0] * 6)
            ixx, iyy, izz, ixy, ixz, iyz = inertia6
            bodies[name] = Body(
                name=name, path=path, mass=self.number(elem, "mass", path, default=0.0),
                mass_center=self.numbers(elem, "mass_center", path, 3, default=[0.0, 0.0, 0.0]),
                inertia=np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]))
        for name, body in bodies.items():
            if not (np.isfinite(body.mass) and body.mass >= 0):
                raise self.error(f"{body.path}/mass", "a body mass in kg, finite and >= 0", body.mass)
        total_kg = sum(body.mass for body in bodies.values())
        if total_kg > MAX_MODEL_MASS_KG:
            heaviest = max(bodies.values(), key=lambda b: b.mass)
            raise self.error("body masses", f"masses in kg (a whole model at most {MAX_MODEL_MASS_KG:g} kg)",
                             f"{total_kg:.6g} kg in all, {heaviest.mass:.6g} kg of it in {heaviest.name}: grams?")
        ground = Body(name=ground_name, path=ground_path, mass=0.0, mass_center=np.zeros(3),
                      inertia=np.zeros((3, 3)))

        # geometry
        for elem, owner in self.pending_geometry:
            geometry = self.read_geometry(elem, owner)
            if geometry is None:
                continue
            target = ground if geometry.body == ground_name else bodies[geometry.body]
            target.geometry.append(geometry)

        wrap_objects: dict[str, WrapObject] = {}
        for elem, owner in self.pending_wraps:
            wrap = self.read_wrap(elem, owner)
            if wrap.name in wrap_objects:
                self.warnings.append(f"wrap object name {wrap.name!r} used twice; the later one "
                                     f"({wrap.frame}) is stored as {wrap.frame}/{wrap.name}")
                wrap_objects[f"{wrap.frame}/{wrap.name}"] = wrap
            else:
                wrap_objects[wrap.name] = wrap

        # joints and coordinates
        joints: dict[str, Joint] = {}
        coordinates: dict[str, Coordinate] = {}
        for elem, jpath in joint_elems:
            joint = self.read_joint(elem, jpath, coordinates)
            if joint is not None:
                joints[joint.name] = joint
        joint_order = self.order_joints(joints, ground_name, bodies)

        # constraints
        constraints: list[CoordinateCoupler] = []
        for elem in self.set_objects(model.find("ConstraintSet")):
            elem = self.merged(elem)
            where = f"/constraintset/{elem.get('name', '')}"
            if elem.tag == "CoordinateCouplerConstraint":
                constraints.append(self.read_coupler(elem, where, coordinates))
            else:
                self.unsupported_element(elem, "ConstraintSet")

        # contact geometry
        for elem in contact_elems:
            elem = self.merged(elem)
            where = f"/contactgeometryset/{elem.get('name', '')}"
            if elem.tag == "Smith2018ContactMesh":
                mesh = self.read_contact_mesh(elem, where)
                contact_meshes[mesh.name] = mesh
            elif elem.tag in _CONTACT_GEOMETRY_TYPES:
                geom = self.read_contact_geometry(elem, where)
                contact_geometry[geom.name] = geom
            else:
                self.unsupported_element(elem, "ContactGeometrySet")

        # forces
        muscles: dict[str, Muscle] = {}
        ligaments: dict[str, Ligament] = {}
        contact_forces: dict[str, ArticularContactForce] = {}
        forces: dict[str, ForceRecord] = {}
        for elem in self.set_objects(model.find("ForceSet")):
            elem = self.merged(elem)
            name = elem.get("name", "")
            where = f"/forceset/{name}"
            if elem.tag in MUSCLE_TYPES:
                muscles[name] = self.read_muscle(elem, where, coordinates)
            elif elem.tag == "Blankevoort1991Ligament":
                ligaments[name] = self.read_ligament(elem, where, coordinates)
            elif elem.tag == "Smith2018ArticularContactForce":
                contact_forces[name] = self.read_contact_force(elem, where, contact_meshes)
            elif elem.tag in SIMPLE_FORCE_TYPES:
                forces[name] = self.read_simple_force(elem, where, coordinates)
            else:
                self.unsupported_element(elem, "ForceSet")

        # markers
        markers: dict[str, Marker] = {}
        for elem in self.set_objects(model.find("MarkerSet")):
            elem = self.merged(elem)
            if elem.tag != "Marker":
                self.unsupported_element(elem, "MarkerSet")
                continue
            marker = self.read_marker(elem, f"/markerset/{elem.get('name', '')}")
            markers[marker.name] = marker

        for set_tag in ("ControllerSet", "ProbeSet"):
            for elem in self.set_objects(model.find(set_tag)):
                self.ignored.append(f"{elem.tag} '{elem.get('name', '')}' ({set_tag})")

        if self.unsupported and not self.skip:
            raise InputError(
                self.path, "unsupported elements",
                "only element types kneeflow can read; pass skip_unsupported=True (CLI flag "
                "--skip-unsupported) to skip them knowingly",
                "; ".join(self.unsupported))

        return OsimModel(
            name=model_name, path=str(self.path), gravity=gravity, ground=ground, bodies=bodies,
            frames=dict(self.frames), joints=joints, coordinates=coordinates, constraints=constraints,
            markers=markers, muscles=muscles, ligaments=ligaments, wrap_objects=wrap_objects,
            contact_meshes=contact_meshes, contact_geometry=contact_geometry,
            contact_forces=contact_forces, forces=forces, joint_order=joint_order,
            skipped=list(self.unsupported), ignored=self.ignored, warnings=self.warnings)

    # ---- pieces -------------------------------------------------------------------------------
    def read_geometry(self, elem: ET.Element, owner: str) -> Geometry | None:
        if elem.tag == "FrameGeometry":
            return None
        name = elem.get("name", "")
        where = f"{owner}/{name}"
        frame = self.frame_ref(where, elem, "socket_frame", where, default="..")
        props = self.generic_properties(elem, where)
        mesh_file = self.text(elem, "mesh_file") if elem.tag == "Mesh" else None
        return Geometry(name=name, type=elem.tag, frame=frame.path, body=frame.body,
                        mesh_file=mesh_file,
                        scale_factors=self.numbers(elem, "scale_factors", where, 3, default=[1, 1, 1]),
                        properties={k: v for k, v in props.items()
                                    if k not in ("socket_frame", "mesh_file", "scale_factors")})

    def read_wrap(self, elem: ET.Element, owner: str) -> WrapObject:
        elem = self.merged(elem)
        name = elem.get("name", "")
        where = f"{owner}/{name}"
        frame = self.resolve_frame(owner)
        rotation = self.numbers(elem, "xyz_body_rotation", where, 3, default=[0, 0, 0])
        translation = self.numbers(elem, "translation", where, 3, default=[0, 0, 0])
        if elem.tag == "WrapEllipsoid":
            dims = {"radii": self.numbers(elem, "dimensions", where, 3)}
        elif elem.tag in ("WrapCylinder", "WrapCylinderObst"):
            dims = {"radius": self.number(elem, "radius", where),
                    "length": self.number(elem, "length", where, default=1.0)}
        elif elem.tag in ("WrapSphere", "WrapSphereObst"):
            dims = {"radius": self.number(elem, "radius", where)}
        elif elem.tag == "WrapTorus":
            dims = {"inner_radius": self.number(elem, "inner_radius", where),
                    "outer_radius": self.number(elem, "outer_radius", where)}
        else:
            dims = {k: v for k, v in self.generic_properties(elem, where).items()
                    if k not in ("xyz_body_rotation", "translation", "quadrant", "active")}
        return WrapObject(name=name, type=elem.tag, frame=frame.path, body=frame.body,
                          xyz_body_rotation=rotation, translation=translation,
                          quadrant=self.text(elem, "quadrant", "all") or "all",
                          active=self.flag(elem, "active", where, True), dimensions=dims,
                          transform=frame.transform @ offset_matrix(translation, rotation))

    def read_coordinate(self, elem: ET.Element, joint: str, where: str) -> dict:
        elem = self.merged(elem)
        name = elem.get("name", "")
        cwhere = f"{where}/{name}"
        rng = self.numbers(elem, "range", cwhere, 2, default=[-10.0, 10.0])
        if rng[1] < rng[0]:
            raise self.error(f"{cwhere}/range", "minimum <= maximum", f"{rng[0]} {rng[1]}")
        default = self.number(elem, "default_value", cwhere, default=0.0)
        clamped = self.flag(elem, "clamped", cwhere, False)
        if clamped and not (rng[0] - 1.5e-8 < default < rng[1] + 1.5e-8):
            raise self.error(f"{cwhere}/default_value", f"a value within the range [{rng[0]}, {rng[1]}] "
                             "of a clamped coordinate", default)
        return dict(name=name, joint=joint, default_value=default, range=rng, clamped=clamped,
                    locked=self.flag(elem, "locked", cwhere, False),
                    prescribed=self.flag(elem, "prescribed", cwhere, False),
                    default_speed_value=self.number(elem, "default_speed_value", cwhere, default=0.0),
                    is_free_to_satisfy_constraints=self.flag(elem, "is_free_to_satisfy_constraints",
                                                             cwhere, False))

    def read_joint(self, elem: ET.Element, jpath: str, coordinates: dict) -> Joint | None:
        name = elem.get("name", "")
        jtype = elem.tag
        declared = {}
        holder = elem.find("coordinates")
        if holder is None:
            holder = elem.find("CoordinateSet")
        coord_elems = [c for c in self.set_objects(holder) if c.tag == "Coordinate"] if holder is not None else []
        for c in coord_elems:
            info = self.read_coordinate(c, name, jpath)
            declared[info["name"]] = info
        declared_order = list(declared)

        x, y, z = np.eye(3)

        def lin(coord):
            return LinearFunction(1.0, 0.0), (coord,)

        zero = (Constant(0.0), ())

        def fixed_axes(spec):
            """spec: list of 6 (function, coords) with the standard axes x, y, z / x, y, z."""
            names = ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3")
            vecs = (x, y, z, x, y, z)
            return [TransformAxis(names[i], tuple(spec[i][1]), vecs[i].copy(), spec[i][0], i < 3)
                    for i in range(6)]

        def need(n):
            if len(declared_order) != n:
                raise self.error(f"{jpath}/coordinates", f"{n} coordinate(s) for a {jtype}",
                                 len(declared_order))
            return declared_order

        if jtype == "CustomJoint":
            axes = self.read_spatial_transform(elem, jpath)
            if axes is None:
                return None
        elif jtype == "WeldJoint":
            need(0)
            axes = fixed_axes([zero] * 6)
        elif jtype == "PinJoint":
            (q,) = need(1)
            axes = fixed_axes([zero, zero, lin(q), zero, zero, zero])
        elif jtype == "SliderJoint":
            (q,) = need(1)
            axes = fixed_axes([zero, zero, zero, lin(q), zero, zero])
        elif jtype == "UniversalJoint":
            q1, q2 = need(2)
            axes = fixed_axes([lin(q1), lin(q2), zero, zero, zero, zero])
        elif jtype in ("BallJoint", "GimbalJoint"):
            q1, q2, q3 = need(3)
            axes = fixed_axes([lin(q1), lin(q2), lin(q3), zero, zero, zero])
        elif jtype == "FreeJoint":
            qs = need(6)
            axes = fixed_axes([lin(q) for q in qs])
        elif jtype == "PlanarJoint":
            qr, qx, qy = need(3)
            axes = fixed_axes([zero, zero, lin(qr), lin(qx), lin(qy), zero])
        else:
            self.unsupported_element(elem, "JointSet")
            return None

        # coordinates in the order they appear in the spatial transform (OpenSim's order)
        order = []
        for axis in axes:
            for c in axis.coordinates:
                if c not in order:
                    order.append(c)
        for c in declared_order:
            if c not in order:
                self.warnings.append(f"coordinate {c} of joint {name} drives no axis")
                order.append(c)
        for c in order:
            if c in coordinates:
                raise self.error(f"{jpath}/coordinates", "coordinate names unique in the model",
                                 f"{c!r} again")
            info = declared.get(c) or dict(name=c, joint=name, default_value=0.0,
                                           range=np.array([-10.0, 10.0]), clamped=False, locked=False,
                                           prescribed=False)
            coordinates[c] = Coordinate(motion_type=self.motion_type(c, axes, jtype), **info)

        parent = self.frame_ref(jpath, elem, "socket_parent_frame", jpath)
        child = self.frame_ref(jpath, elem, "socket_child_frame", jpath)
        if parent.body == child.body:
            raise self.error(f"{jpath}", "parent and child frames on different bodies",
                             f"both on {parent.body}")
        return Joint(name=name, type=jtype, parent_frame=parent.path, child_frame=child.path,
                     parent_body=parent.body, child_body=child.body, parent_offset=parent.transform,
                     child_offset=child.transform, coordinates=order, axes=axes)

    @staticmethod
    def motion_type(coord: str, axes: list[TransformAxis], jtype: str) -> str:
        """CustomJoint::constructCoordinates: pure (linear, slope +-1) rotation/translation wins."""
        mt = None
        for j, axis in enumerate(axes):
            if coord not in axis.coordinates:
                continue
            if unit_slope(axis.function):
                mt = "rotational" if j < 3 else "translational"
            elif mt is None:
                mt = "coupled"
        return mt or "coupled"

    def read_spatial_transform(self, elem: ET.Element, jpath: str) -> list[TransformAxis] | None:
        st = elem.find("SpatialTransform")
        names = ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3")
        defaults = np.vstack([np.eye(3), np.eye(3)])
        found = {}
        if st is not None:
            for ta in st.findall("TransformAxis"):
                found[ta.get("name", "")] = ta
            if not set(found) <= set(names):
                # unnamed axes: take them in order
                listed = st.findall("TransformAxis")
                found = {names[i]: ta for i, ta in enumerate(listed[:6])}
        axes = []
        for i, axis_name in enumerate(names):
            ta = found.get(axis_name)
            where = f"{jpath}/SpatialTransform/{axis_name}"
            if ta is None:
                axes.append(TransformAxis(axis_name, (), defaults[i].copy(), Constant(0.0), i < 3))
                continue
            coords = tuple((self.text(ta, "coordinates") or "").split())
            if len(coords) > 1:
                self.unsupported.append(f"TransformAxis '{axis_name}' with {len(coords)} coordinates ({jpath})")
                return None
            vec = self.numbers(ta, "axis", where, 3, default=defaults[i])
            norm = float(np.linalg.norm(vec))
            if not norm > 0:
                raise self.error(f"{where}/axis", "a non-zero axis", " ".join(map(str, vec)))
            func_elem = None
            for child in ta:
                if isinstance(child.tag, str) and child.tag not in ("coordinates", "axis"):
                    func_elem = child
                    break
            default_func = LinearFunction(1.0, 0.0) if coords else Constant(0.0)
            func = self.function(func_elem, where, default=default_func)   # a Constant ignores q
            axes.append(TransformAxis(axis_name, coords, vec / norm, func, i < 3))
        for start in (0, 3):
            a, b, c = (axes[start + k].axis for k in range(3))
            if (np.linalg.norm(np.cross(a, b)) < 1e-5 or np.linalg.norm(np.cross(a, c)) < 1e-5
                    or np.linalg.norm(np.cross(b, c)) < 1e-5):
                raise self.error(f"{jpath}/SpatialTransform", "non-collinear axes",
                                 "collinear " + ("rotation" if start == 0 else "translation") + " axes")
        return axes

    def order_joints(self, joints: dict[str, Joint], ground: str, bodies: dict) -> list[str]:
        """Joints from ground outwards; marks joints whose child is the inboard body as reversed."""
        placed = {ground}
        order: list[str] = []
        remaining = dict(joints)
        progress = True
        while remaining and progress:
            progress = False
            for name, joint in list(remaining.items()):
                p_in, c_in = joint.parent_body in placed, joint.child_body in placed
                if p_in and c_in:
                    continue
                if p_in:
                    placed.add(joint.child_body)
                elif c_in:
                    joint.reversed = True
                    placed.add(joint.parent_body)
                else:
                    continue
                order.append(name)
                del remaining[name]
                progress = True
        for name, joint in remaining.items():
            if joint.parent_body in placed and joint.child_body in placed:
                self.unsupported.append(f"{joint.type} '{name}' (closes a kinematic loop)")
            else:
                self.unsupported.append(f"{joint.type} '{name}' (not connected to ground)")
        for body in bodies:
            if body not in placed:
                self.warnings.append(f"body {body} has no joint to ground; OpenSim would give it a "
                                     "FreeJoint: its pose is the ground frame at default coordinates")
        return order

    def coordinate_name(self, ref: str | None, where: str, coordinates: dict) -> str | None:
        if ref is None or ref.strip() == "":
            return None
        name = ref.strip().rstrip("/").split("/")[-1]
        if name not in coordinates:
            raise self.error(where, "the path or name of a coordinate of the model", repr(ref))
        return name

    def read_coupler(self, elem: ET.Element, where: str, coordinates: dict) -> CoordinateCoupler:
        indep = (self.text(elem, "independent_coordinate_names") or "").split()
        dep = self.text(elem, "dependent_coordinate_name") or ""
        for c in [*indep, dep]:
            if c not in coordinates:
                raise self.error(f"{where}", "independent/dependent coordinates of the model", repr(c))
        holder = elem.find("coupled_coordinates_function")
        func_elem = None
        if holder is not None:
            kids = [k for k in holder if isinstance(k.tag, str)]
            func_elem = kids[0] if kids else None
        func = self.function(func_elem, f"{where}/coupled_coordinates_function")
        if func.n_args != 0 and len(indep) != 1:
            self.unsupported.append(f"CoordinateCouplerConstraint '{elem.get('name', '')}' "
                                    f"({len(indep)} independent coordinates)")
        enforced = self.flag(elem, "isEnforced", where, True)
        if elem.find("isDisabled") is not None:
            enforced = not self.flag(elem, "isDisabled", where, False)
        return CoordinateCoupler(name=elem.get("name", ""), independent=indep, dependent=dep, function=func,
                                 scale_factor=self.number(elem, "scale_factor", where, default=1.0),
                                 enforced=enforced)

    def read_marker(self, elem: ET.Element, where: str) -> Marker:
        ref = self.text(elem, "socket_parent_frame")
        if ref is None:
            ref = self.text(elem, "body")       # OpenSim 3 marker files
            if ref is not None and not ref.startswith("/"):
                ref = f"/bodyset/{ref}" if ref != "ground" else "/ground"
        if ref is None:
            raise self.error(f"{where}/socket_parent_frame", "the path of the marker's frame", "nothing")
        frame = self.resolve_frame(self.lookup(where, ref, f"{where}/socket_parent_frame"))
        loc = self.numbers(elem, "location", where, 3, default=[0, 0, 0])
        return Marker(name=elem.get("name", ""), frame=frame.path, body=frame.body, location=loc,
                      location_in_body=(frame.transform @ np.append(loc, 1.0))[:3],
                      fixed=self.flag(elem, "fixed", where, False))

    def read_path(self, elem: ET.Element, where: str, coordinates: dict) -> GeometryPath:
        gp = elem.find("GeometryPath")
        if gp is None:
            others = [c for c in elem if isinstance(c.tag, str) and c.tag.endswith("Path")]
            if others:                  # e.g. OpenSim 4.5's FunctionBasedPath
                self.unsupported_element(others[0], f"path of {where}")
                return GeometryPath(points=[], wraps=[])
            raise self.error(f"{where}/GeometryPath", "a GeometryPath with path points", "none")
        gp_where = f"{where}/{gp.get('name', 'geometrypath')}"
        points = []
        for p in self.set_objects(gp.find("PathPointSet")):
            pwhere = f"{gp_where}/{p.get('name', '')}"
            if p.tag not in ("PathPoint", "ConditionalPathPoint", "MovingPathPoint"):
                self.unsupported_element(p, f"path point in {where}")
                continue
            ref = self.text(p, "socket_parent_frame")
            if ref is None:
                ref = self.text(p, "body")
                if ref is not None and not ref.startswith("/"):
                    ref = f"/bodyset/{ref}"
            if ref is None:
                raise self.error(f"{pwhere}/socket_parent_frame", "the path of the point's frame", "nothing")
            frame = self.resolve_frame(self.lookup(pwhere, ref, f"{pwhere}/socket_parent_frame"))
            loc = self.numbers(p, "location", pwhere, 3, default=[0, 0, 0])
            point = PathPoint(name=p.get("name", ""), type=p.tag, frame=frame.path, body=frame.body,
                              location=loc, frame_in_body=frame.transform)
            if p.tag == "ConditionalPathPoint":
                cref = self.text(p, "socket_coordinate") or self.text(p, "coordinate")
                point.coordinate = self.coordinate_name(cref, f"{pwhere}/socket_coordinate", coordinates)
                if point.coordinate is None:
                    raise self.error(f"{pwhere}/socket_coordinate", "the coordinate of a ConditionalPathPoint",
                                     "nothing")
                point.range = self.numbers(p, "range", pwhere, 2)
            elif p.tag == "MovingPathPoint":
                coords, funcs = [], []
                for axis in ("x", "y", "z"):
                    cref = self.text(p, f"socket_{axis}_coordinate") or self.text(p, f"{axis}_coordinate")
                    coords.append(self.coordinate_name(cref, f"{pwhere}/socket_{axis}_coordinate", coordinates))
                    holder = p.find(f"{axis}_location")
                    func_elem = None
                    if holder is not None:
                        kids = [k for k in holder if isinstance(k.tag, str)]
                        func_elem = kids[0] if kids else None
                    funcs.append(self.function(func_elem, f"{pwhere}/{axis}_location",
                                               default=Constant(float(loc["xyz".index(axis)]))))
                    if coords[-1] is None and funcs[-1].n_args:
                        raise self.error(f"{pwhere}/socket_{axis}_coordinate",
                                         f"a coordinate for the {axis}_location function", "nothing")
                point.moving_coordinates = tuple(coords)
                point.location_functions = tuple(funcs)
            points.append(point)
        wraps = []
        for w in self.set_objects(gp.find("PathWrapSet")):
            wwhere = f"{gp_where}/{w.get('name', '')}"
            if w.tag != "PathWrap":
                self.unsupported_element(w, f"path wrap in {where}")
                continue
            rng = self.numbers(w, "range", wwhere, 2, default=[-1, -1])
            wraps.append(PathWrap(wrap_object=self.text(w, "wrap_object") or "",
                                  method=self.text(w, "method", "hybrid") or "hybrid",
                                  range=(int(rng[0]), int(rng[1])), name=w.get("name", "")))
        return GeometryPath(points=points, wraps=wraps)

    def read_muscle(self, elem: ET.Element, where: str, coordinates: dict) -> Muscle:
        defaults = _MUSCLE_DEFAULTS.get(elem.tag, {})
        curves = {}
        for child in elem:
            if isinstance(child.tag, str) and child.tag.endswith("Curve"):
                params = dict(_CURVE_DEFAULTS.get(child.tag, {}))
                params.update(self.generic_properties(child, f"{where}/{child.tag}"))
                curves[child.tag] = params
        props = dict(defaults)
        props.update({k: v for k, v in self.generic_properties(elem, where).items()
                      if k not in ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
                                   "pennation_angle_at_optimal", "max_contraction_velocity", "appliesForce")
                      and not k.endswith("Curve")})
        return Muscle(
            name=elem.get("name", ""), type=elem.tag,
            max_isometric_force=self.number(elem, "max_isometric_force", where),
            optimal_fiber_length=self.number(elem, "optimal_fiber_length", where),
            tendon_slack_length=self.number(elem, "tendon_slack_length", where),
            pennation_angle_at_optimal=self.number(elem, "pennation_angle_at_optimal", where, default=0.0),
            max_contraction_velocity=self.number(elem, "max_contraction_velocity", where,
                                                 default=defaults.get("max_contraction_velocity", 10.0)),
            path=self.read_path(elem, where, coordinates), curves=curves, properties=props,
            applies_force=self.flag(elem, "appliesForce", where, True))

    def read_ligament(self, elem: ET.Element, where: str, coordinates: dict) -> Ligament:
        return Ligament(
            name=elem.get("name", ""),
            linear_stiffness=self.number(elem, "linear_stiffness", where),
            slack_length=self.number(elem, "slack_length", where),
            transition_strain=self.number(elem, "transition_strain", where,
                                          default=_LIGAMENT_DEFAULTS["transition_strain"]),
            damping=self.number(elem, "damping_coefficient", where,
                                default=_LIGAMENT_DEFAULTS["damping_coefficient"]),
            path=self.read_path(elem, where, coordinates),
            applies_force=self.flag(elem, "appliesForce", where, True))

    def contact_frame(self, elem, where):
        frame = self.frame_ref(where, elem, "socket_frame", where)
        loc = self.numbers(elem, "location", where, 3, default=[0, 0, 0])
        ori = self.numbers(elem, "orientation", where, 3, default=[0, 0, 0])
        return frame, frame.transform @ offset_matrix(loc, ori)

    def read_contact_mesh(self, elem: ET.Element, where: str) -> ContactMesh:
        frame, transform = self.contact_frame(elem, where)
        scale_ref = self.text(elem, "socket_scale_frame")
        scale_frame = None
        if scale_ref:
            scale_frame = self.lookup(where, scale_ref, f"{where}/socket_scale_frame")
        mesh_file = self.text(elem, "mesh_file")
        if not mesh_file:
            raise self.error(f"{where}/mesh_file", "the contact mesh file name", "nothing")
        return ContactMesh(
            name=elem.get("name", ""), mesh_file=mesh_file, frame=frame.path, body=frame.body,
            transform=transform, elastic_modulus=self.number(elem, "elastic_modulus", where),
            poissons_ratio=self.number(elem, "poissons_ratio", where),
            thickness=self.number(elem, "thickness", where),
            use_variable_thickness=self.flag(elem, "use_variable_thickness", where, False),
            mesh_back_file=self.text(elem, "mesh_back_file") or None,
            min_thickness=self.optional_number(elem, "min_thickness", where),
            max_thickness=self.optional_number(elem, "max_thickness", where),
            scale_frame=scale_frame,
            scale_factors=self.numbers(elem, "scale_factors", where, 3, default=[1, 1, 1]))

    def read_contact_geometry(self, elem: ET.Element, where: str) -> ContactGeometry:
        frame, transform = self.contact_frame(elem, where)
        props = {k: v for k, v in self.generic_properties(elem, where).items()
                 if k not in ("socket_frame", "location", "orientation")}
        return ContactGeometry(name=elem.get("name", ""), type=elem.tag, frame=frame.path, body=frame.body,
                               transform=transform, properties=props)

    def read_contact_force(self, elem: ET.Element, where: str, meshes: dict) -> ArticularContactForce:
        names = []
        for tag in ("socket_casting_mesh", "socket_target_mesh"):
            ref = self.text(elem, tag)
            if not ref:
                raise self.error(f"{where}/{tag}", "the path of a Smith2018ContactMesh", "nothing")
            mesh = ref.rstrip("/").split("/")[-1]
            if mesh not in meshes:
                raise self.error(f"{where}/{tag}", "a Smith2018ContactMesh of the ContactGeometrySet", repr(ref))
            names.append(mesh)
        lumped = self.text(elem, "use_lumped_contact_model")
        return ArticularContactForce(
            name=elem.get("name", ""), casting_mesh=names[0], target_mesh=names[1],
            min_proximity=self.optional_number(elem, "min_proximity", where),
            max_proximity=self.optional_number(elem, "max_proximity", where),
            elastic_foundation_formulation=self.text(elem, "elastic_foundation_formulation"),
            use_lumped_contact_model=None if lumped is None else self.flag(elem, "use_lumped_contact_model",
                                                                            where, False),
            applies_force=self.flag(elem, "appliesForce", where, True))

    def read_simple_force(self, elem: ET.Element, where: str, coordinates: dict) -> ForceRecord:
        props = self.generic_properties(elem, where)
        coord = props.get("coordinate")
        if isinstance(coord, str) and coord and coord.split("/")[-1] not in coordinates:
            raise self.error(f"{where}/coordinate", "a coordinate of the model", repr(coord))
        return ForceRecord(name=elem.get("name", ""), type=elem.tag, properties=props)


class _UnevaluableFunction(Function):
    """Placeholder for a skipped (unsupported) function: evaluating it is an error."""

    def __init__(self, type_name: str, where: str):
        self.type_name = type_name
        self.where = where

    def _eval(self, x, derivative):
        raise InputError(None, self.where, "a supported function type (it was skipped as unsupported)",
                         self.type_name)


def parse_osim(path, skip_unsupported: bool = False) -> OsimModel:
    """Read an OpenSim 4.x ``.osim`` file. Bad input raises :class:`kneeflow.errors.InputError`."""
    return _Reader(Path(path), skip_unsupported).read()


# ---------------------------------------------------------------------------------------------
# stand-alone marker and force sets (e.g. DM_markers.xml, DM_reserve_actuators.xml)
# ---------------------------------------------------------------------------------------------


def _load_xml(path: Path) -> ET.Element:
    if not path.is_file():
        raise InputError(path, "file", "an existing OpenSim XML file", "no such file")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(path, "XML", "well-formed XML", str(exc)) from None


def parse_marker_set(path, model: OsimModel) -> dict[str, Marker]:
    """Markers of a stand-alone MarkerSet file (OpenSim 3 ``<body>`` or 4 ``socket_parent_frame``)."""
    path = Path(path)
    root = _load_xml(path)
    holder = root if root.tag == "MarkerSet" else root.find(".//MarkerSet")
    if holder is None:
        raise InputError(path, "MarkerSet", "a <MarkerSet> element", f"<{root.tag}>")
    reader = _Reader(path, True)
    for fpath, frame in model.frames.items():
        reader.frames[fpath] = frame
        if frame.parent is None:
            reader.base_frames[fpath] = frame.body
        else:
            reader.offset_specs[fpath] = (frame.name, frame.parent, fpath, frame.translation, frame.orientation)
    out = {}
    for elem in _Reader.set_objects(holder):
        if elem.tag == "Marker":
            marker = reader.read_marker(elem, f"/markerset/{elem.get('name', '')}")
            out[marker.name] = marker
    return out


def parse_force_set(path, model: OsimModel | None = None) -> dict[str, ForceRecord]:
    """Simple force records (e.g. reserve ``CoordinateActuator``s) of a stand-alone ForceSet file."""
    path = Path(path)
    root = _load_xml(path)
    holder = root if root.tag == "ForceSet" else root.find(".//ForceSet")
    if holder is None:
        raise InputError(path, "ForceSet", "a <ForceSet> element", f"<{root.tag}>")
    reader = _Reader(path, False)
    coords = model.coordinates if model is not None else None
    out, unsupported = {}, []
    for elem in _Reader.set_objects(holder):
        where = f"/forceset/{elem.get('name', '')}"
        if elem.tag in SIMPLE_FORCE_TYPES:
            props = reader.generic_properties(elem, where)
            coord = props.get("coordinate")
            if coords is not None and isinstance(coord, str) and coord.split("/")[-1] not in coords:
                raise InputError(path, f"{where}/coordinate", "a coordinate of the model", repr(coord))
            out[elem.get("name", "")] = ForceRecord(elem.get("name", ""), elem.tag, props)
        else:
            unsupported.append(f"{elem.tag} '{elem.get('name', '')}'")
    if unsupported:
        raise InputError(path, "unsupported elements", "simple actuator/force records "
                         f"({', '.join(SIMPLE_FORCE_TYPES)})", "; ".join(unsupported))
    return out

