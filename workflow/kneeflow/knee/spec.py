"""How to build a knee model, as a small picklable value (:class:`KneeSpec`), and a per-process
cache of the built knees (:func:`cached_knee`): worker processes of the calibration and the
prediction rebuild a knee once each, or inherit it from a forked parent."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class KneeSpec:
    """The arguments of :func:`kneeflow.knee.model.knee_from_osim`, hashable."""

    path: str
    contact: str | tuple = "ef"           # one model for all pairs, or ((pair, model), ...)
    geometry_dir: str | None = None
    derived_meshes: tuple = ()            # ((mesh file, offset_of, offset_m), ...)
    fe_settings: tuple = ()               # ((key, value), ...)
    ef_settings: tuple = ()               # ((key, value), ...): elastic-foundation pairs

    def build(self):
        from .model import knee_from_osim
        derived = {m: {"offset_of": src, "offset_m": t} for m, src, t in self.derived_meshes}
        contact = dict(self.contact) if isinstance(self.contact, tuple) else self.contact
        return knee_from_osim(self.path, contact=contact, geometry_dir=self.geometry_dir,
                              derived_meshes=derived or None, fe_settings=dict(self.fe_settings) or None,
                              contact_settings=dict(self.ef_settings) or None)


_KNEES: dict = {}


def cached_knee(spec: KneeSpec):
    """The knee of ``spec``, built once per process."""
    if spec not in _KNEES:
        _KNEES[spec] = spec.build()
    return _KNEES[spec]


def clear_knee_cache() -> None:
    """Forget the built knees (benchmarks timing the build)."""
    _KNEES.clear()


#: the calibration's and the prediction's contact unless their config section names one (issue 5:
#: finite-element contact by default): the tibiofemoral pair by finite elements of its casting
#: solid (the insert), the patellofemoral pair by elastic foundation (the assembled knee's
#: patellar button is a surface, not a solid), its force then along the femoral component's
#: normal (:func:`kneeflow.knee.model.knee_from_osim`)
DEFAULT_CONTACT = {"tibiofemoral": "fe", "patellofemoral": "ef"}


def knee_spec_from_config(knee_path, section: dict, geometry_dir=None) -> KneeSpec:
    """A spec from a config section: ``contact`` (one model, per pair or per role; default
    :data:`DEFAULT_CONTACT`), ``fe`` and ``ef`` settings, ``derived_meshes`` ({mesh file:
    {offset_of, offset_m}})."""
    derived = tuple((m, d["offset_of"], float(d["offset_m"])) for m, d in (section.get("derived_meshes") or {}).items())
    contact = section.get("contact", DEFAULT_CONTACT)
    contact = tuple(sorted(contact.items())) if isinstance(contact, dict) else contact
    fe = tuple(sorted((section.get("fe") or {}).items()))
    ef = tuple(sorted((section.get("ef") or {}).items()))
    return KneeSpec(str(Path(knee_path)), contact, str(geometry_dir) if geometry_dir else None, derived, fe, ef)
