"""Calibrated ligament parameters: their bounds from config, checks, and applying them to a knee.

A parameter is one property of one ligament bundle:

* ``stiffness``: the bundle's total Blankevoort stiffness k (N per unit strain; the sum over its
  strands, shared in proportion to their current k, :meth:`StrandSet.with_bundle_properties`);
* ``reference_strain``: the bundle's strain e_ref at the knee's reference pose (its default
  coordinates), the mean over its strands. Every strand keeps its own deviation from the mean in
  the model: strand i gets l0_i = l_ref,i / (1 + e_ref + d_i) (Blankevoort et al. 1991; DESIGN.md
  "The knee model"), so the whole bundle's reference strain shifts and the nominal value is the
  model itself (:meth:`StrandSet.with_bundle_properties`). Bounds may be given as a stretch ratio
  l_ref / l0 (Ali et al. 2020 quote 0.85-1.15 for ACLam): ``reference_stretch`` in config is
  converted, e = stretch - 1.
* ``femoral_offset_ap_mm`` / ``tibial_offset_ap_mm``: the bundle's femoral (tibial) attachments
  moved along that bone's anterior (body X) axis, bounds in mm in config, metres inside
  (``femoral_offset_ap_m``); nominal 0. Reference strains are taken after the move, so a moved
  bundle keeps its reference strain unless that is calibrated too.

Config (``calibration.parameters``), one entry per parameter::

    - {bundle: ACLam, property: stiffness, lower: 2000, upper: 6000, sd: 800}
    - {bundle: ACLam, property: reference_stretch, lower: 0.85, upper: 1.15, sd: 0.05}
    - {bundle: MCLs, property: reference_strain, lower: -0.05, upper: 0.08}
    - {bundle: MCLs, property: stiffness, relative: [0.5, 2.0]}        # x the model's value

``relative`` bounds are factors of the model's nominal value (stiffness) or offsets added to it
(reference strain), for bundles without a literature bound at hand. ``sd`` (for the sensitivity
analysis; a stretch's sd is the strain's) defaults to a quarter of the range. Every problem is an
:class:`InputError` naming the config field: lower not below upper, an unknown bundle or
property, a repeated entry, a negative stiffness.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..errors import InputError

PROPERTIES = ("stiffness", "reference_strain", "reference_stretch", "femoral_offset_ap_mm", "tibial_offset_ap_mm")
OFFSETS = {"femoral_offset_ap_m": "femur", "tibial_offset_ap_m": "tibia"}


@dataclass(frozen=True)
class Parameter:
    """One calibrated property of one bundle; bounds and ``sd`` in the property's SI unit
    (stiffness N per unit strain; reference strain dimensionless)."""

    bundle: str
    property: str
    lower: float
    upper: float
    nominal: float
    sd: float

    @property
    def name(self) -> str:
        return f"{self.bundle}.{self.property}"


def _number(entry: dict, key: str, where: str) -> float:
    try:
        value = float(entry[key])
    except (TypeError, ValueError):
        raise InputError(None, f"{where}.{key}", "a number", repr(entry.get(key))) from None
    if not np.isfinite(value):
        raise InputError(None, f"{where}.{key}", "a finite number", repr(entry.get(key)))
    return value


def nominal_values(knee) -> dict[str, dict[str, float]]:
    """Bundle -> {stiffness (N/strain, summed), reference_strain (mean over strands at the default pose)}."""
    q = knee.coordinate_matrix(knee.osim.coordinates[knee.flexion].default_value, knee.default_secondary()[None])
    lengths = knee.ligament_paths.lengths(q)[0]
    strains = knee.strands.reference_strains(lengths)
    return {b: {"stiffness": float(knee.strands.stiffness_n[idx].sum()), "reference_strain": strains[b]}
            for b, idx in knee.strands.bundles.items()}


def parameter_space(entries: list[dict], knee) -> list[Parameter]:
    """The calibrated parameters from config entries (see the module docstring), checked against
    the knee's bundles."""
    if not entries:
        raise InputError(None, "calibration.parameters", "at least one {bundle, property, bounds} entry", "none")
    nominal = nominal_values(knee)
    out, seen = [], set()
    for k, entry in enumerate(entries):
        where = f"calibration.parameters[{k}]"
        if not isinstance(entry, dict):
            raise InputError(None, where, "a mapping with bundle, property and bounds", repr(entry))
        bundle, prop = entry.get("bundle"), entry.get("property")
        if bundle not in nominal:
            raise InputError(None, f"{where}.bundle", f"a ligament bundle of the knee ({', '.join(nominal)})",
                             repr(bundle))
        if prop not in PROPERTIES:
            raise InputError(None, f"{where}.property", f"one of {', '.join(PROPERTIES)}", repr(prop))
        key = {"reference_stretch": "reference_strain", "femoral_offset_ap_mm": "femoral_offset_ap_m",
               "tibial_offset_ap_mm": "tibial_offset_ap_m"}.get(prop, prop)
        scale = 1e-3 if key in OFFSETS else 1.0
        base = nominal[bundle].get(key, 0.0)
        if "relative" in entry:
            rel = entry["relative"]
            if not (isinstance(rel, (list, tuple)) and len(rel) == 2):
                raise InputError(None, f"{where}.relative", "[low, high]", repr(rel))
            lo, hi = (_number({"v": v}, "v", f"{where}.relative") for v in rel)
            lower, upper = (base * lo, base * hi) if key == "stiffness" else (base + scale * lo, base + scale * hi)
        else:
            lower, upper = scale * _number(entry, "lower", where), scale * _number(entry, "upper", where)
            if prop == "reference_stretch":
                if lower <= 0:
                    raise InputError(None, f"{where}.lower", "a stretch ratio l_ref / l0 > 0", lower)
                lower, upper = lower - 1.0, upper - 1.0
        if not lower < upper:
            raise InputError(None, f"{where}", "lower < upper", f"lower {lower:g}, upper {upper:g}")
        if key == "stiffness" and lower < 0:
            raise InputError(None, f"{where}.lower", "a non-negative stiffness (N per unit strain)", lower)
        if key == "reference_strain" and lower <= -1:
            raise InputError(None, f"{where}.lower", "a reference strain above -1", lower)
        sd = scale * _number(entry, "sd", where) if "sd" in entry else 0.25 * (upper - lower)
        if sd <= 0:
            raise InputError(None, f"{where}.sd", "a positive standard deviation", sd)
        name = f"{bundle}.{key}"
        if name in seen:
            raise InputError(None, where, f"one entry per bundle and property ({name} given twice)")
        seen.add(name)
        out.append(Parameter(bundle, key, lower, upper, base, sd))
    return out


def split_parameters(knee, values: dict[str, float], source=None) -> tuple[dict, dict, dict]:
    """``values`` by property: (stiffness {bundle: N}, reference strain {bundle: strain}, offsets
    {(bundle, end): m}); names that are not ``<bundle of the knee>.<property>`` are one
    :class:`InputError` naming ``source`` (e.g. the calibrated.yaml they came from)."""
    stiffness, strain, offsets = {}, {}, {}
    for name, value in values.items():
        bundle, _, prop = name.partition(".")
        if prop == "stiffness":
            stiffness[bundle] = float(value)
        elif prop == "reference_strain":
            strain[bundle] = float(value)
        elif prop in OFFSETS:
            offsets[(bundle, OFFSETS[prop])] = float(value)
        else:
            raise InputError(source, f"parameter {name}", "<bundle>.stiffness, .reference_strain, "
                             ".femoral_offset_ap_m or .tibial_offset_ap_m", "another property")
    unknown = sorted((set(stiffness) | set(strain) | {b for b, _ in offsets}) - set(knee.strands.bundles))
    if unknown:
        raise InputError(source, f"parameters {', '.join(unknown)}", "bundles of the knee "
                         f"({', '.join(knee.strands.bundles)})", "not in the knee")
    return stiffness, strain, offsets


def apply_parameters(knee, values: dict[str, float], source=None):
    """A copy of ``knee`` with ``values`` ({"<bundle>.stiffness" | "<bundle>.reference_strain" |
    "<bundle>.femoral_offset_ap_m" | "<bundle>.tibial_offset_ap_m": value}) applied: attachments
    moved first (copies of the moved strands' paths; evaluators rebuilt), then stiffnesses and
    slack lengths (reference lengths at the knee's default pose). The original is unchanged.
    ``source``: the file the values came from, named by an error (:func:`split_parameters`)."""
    stiffness, strain, offsets = split_parameters(knee, values, source)
    q = knee.coordinate_matrix(knee.osim.coordinates[knee.flexion].default_value, knee.default_secondary()[None])
    # each strand's reference strain before any move: the within-bundle pattern that is kept
    pattern = knee.strands.strains(knee.ligament_paths.lengths(q)[0])
    if any(v != 0.0 for v in offsets.values()):
        # a moved bundle keeps its reference strains unless its reference strain is given too
        before = nominal_values(knee)
        for bundle, _ in offsets:
            strain.setdefault(bundle, before[bundle]["reference_strain"])
        knee = _moved_attachments(knee, offsets)
    if not stiffness and not strain:
        return knee
    lengths = knee.ligament_paths.lengths(q)[0]
    return replace(knee, strands=knee.strands.with_bundle_properties(lengths, stiffness, strain, pattern))


def _moved_attachments(knee, offsets: dict):
    """The knee with each (bundle, bone) offset applied to the bundle's points on that bone (its
    femur or tibia body): along the body's X (anterior) axis, in metres."""
    import copy

    from ..ms.paths import PathSet

    bodies = {"femur": knee.femur, "tibia": knee.tibia}
    ligaments = dict(knee.osim.ligaments)
    for index, name in enumerate(knee.strands.names):
        moved = [(bodies[bone], d) for (bundle, bone), d in offsets.items()
                 if bundle == knee.strands.bundle[index] and d != 0.0]
        if not moved:
            continue
        ligament = copy.deepcopy(ligaments[name])
        for body, d in moved:
            for point in ligament.path.points:
                if point.body == body:
                    # location is in the point's frame: the body's X axis expressed in that frame
                    axis = point.frame_in_body[:3, :3].T @ np.array([1.0, 0.0, 0.0])
                    point.location = np.asarray(point.location, float) + d * axis
        ligaments[name] = ligament
    osim = replace(knee.osim, ligaments=ligaments)
    paths = PathSet(osim, [osim.ligaments[n].path for n in knee.strands.names], list(knee.strands.names))
    return replace(knee, osim=osim, ligament_paths=paths).finalize()
