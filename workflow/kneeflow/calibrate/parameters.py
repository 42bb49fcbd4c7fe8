"""Calibrated ligament parameters: their bounds from config, checks, and applying them to a knee.

A parameter is one property of one ligament bundle:

* ``stiffness``: the bundle's total Blankevoort stiffness k (N per unit strain; the sum over its
  strands, shared in proportion to their current k, :meth:`StrandSet.with_bundle_properties`);
* ``reference_strain``: the bundle's strain e_ref at the knee's reference pose (its default
  coordinates), setting every strand's slack length l0 = l_ref / (1 + e_ref) (Blankevoort et al.
  1991; DESIGN.md "The knee model"). Bounds may be given as a stretch ratio l_ref / l0 (Ali et al.
  2020 quote 0.85-1.15 for ACLam): ``reference_stretch`` in config is converted, e = stretch - 1.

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

PROPERTIES = ("stiffness", "reference_strain", "reference_stretch")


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
        key = "reference_strain" if prop == "reference_stretch" else prop
        base = nominal[bundle][key]
        if "relative" in entry:
            rel = entry["relative"]
            if not (isinstance(rel, (list, tuple)) and len(rel) == 2):
                raise InputError(None, f"{where}.relative", "[low, high]", repr(rel))
            lo, hi = (_number({"v": v}, "v", f"{where}.relative") for v in rel)
            lower, upper = (base * lo, base * hi) if key == "stiffness" else (base + lo, base + hi)
        else:
            lower, upper = _number(entry, "lower", where), _number(entry, "upper", where)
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
        sd = _number(entry, "sd", where) if "sd" in entry else 0.25 * (upper - lower)
        if sd <= 0:
            raise InputError(None, f"{where}.sd", "a positive standard deviation", sd)
        name = f"{bundle}.{key}"
        if name in seen:
            raise InputError(None, where, f"one entry per bundle and property ({name} given twice)")
        seen.add(name)
        out.append(Parameter(bundle, key, lower, upper, base, sd))
    return out


def apply_parameters(knee, values: dict[str, float]):
    """A copy of ``knee`` with ``values`` ({"<bundle>.stiffness" | "<bundle>.reference_strain":
    value}) applied: new strand stiffnesses and slack lengths (reference lengths at the knee's
    default pose). The OpenSim model and contact models are shared, not copied."""
    stiffness, strain = {}, {}
    for name, value in values.items():
        bundle, _, prop = name.partition(".")
        if prop == "stiffness":
            stiffness[bundle] = float(value)
        elif prop == "reference_strain":
            strain[bundle] = float(value)
        else:
            raise InputError(None, f"parameter {name}", "<bundle>.stiffness or <bundle>.reference_strain")
    unknown = sorted((set(stiffness) | set(strain)) - set(knee.strands.bundles))
    if unknown:
        raise InputError(None, f"parameters {', '.join(unknown)}", "bundles of the knee "
                         f"({', '.join(knee.strands.bundles)})")
    q = knee.coordinate_matrix(knee.osim.coordinates[knee.flexion].default_value, knee.default_secondary()[None])
    lengths = knee.ligament_paths.lengths(q)[0]
    return replace(knee, strands=knee.strands.with_bundle_properties(lengths, stiffness, strain))
