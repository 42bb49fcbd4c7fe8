"""Model scaling from a static trial, and the scaled-model file the stage reloads.

:func:`scale_model` follows OpenSim's ScaleTool:

1. **Scale factors.** For every segment, the ratio of measured to model distances of marker pairs
   (each measured distance averaged over the frames of the quiet window where both markers are
   present; model distances at the default pose, or at the static IK pose with
   ``model_pose="static"``), averaged over the segment's pairs. One factor per segment,
   applied to all three axes (anisotropic factors can be given in ``manual_scale``). By default
   every body is a segment and its pairs are all pairs of *its own* markers (rigidly attached,
   so their distance depends on the segment size only) at least ``min_pair_distance_m`` apart.
   Bodies without usable pairs take the factor of the nearest body in the tree that has one
   (the parent side first), reported in ``report["inherited"]``.
2. **Geometry.** Applied per body (:func:`apply_scale_factors`): joint frame offsets and every
   offset frame, the translation functions of joints that are not pure coordinates (OpenSim's
   ``SpatialTransform::scale``, by the parent body's factors), path points (moving path points:
   their location functions), wrap objects (position and dimensions), markers, attached geometry
   and contact meshes (scale factors), mass centres and inertias (equivalent-ellipsoid scaling).
3. **Mass.** With ``mass_kg`` the body masses are set so that they total the subject mass,
   distributed in proportion to (model mass x product of the three scale factors), i.e. by
   scaled volume (``mass_distribution="scale"``) or to the model masses alone
   (``"preserve"``, OpenSim's *preserve mass distribution*). Without ``mass_kg`` masses are kept.
4. **Muscles and ligaments.** Optimal fibre length and tendon slack length of every muscle, and
   the slack length of every ligament, are multiplied by the ratio of the path length after to
   before scaling at the default pose (OpenSim's ``Muscle::postScale``). Path lengths here are
   the straight-line lengths through the active path points (wrap surfaces not applied).
5. **Marker placement.** Inverse kinematics of the scaled model on the window-averaged static
   markers, then every (non-fixed) marker is moved, in its body frame, towards its measured
   position, by at most ``max_marker_offset_m`` (15 mm) per axis in total; repeated
   ``placement_iterations`` times.

The report gives scale factors per segment (with every pair), the inherited ones, masses, the
muscle-tendon length ratios, marker offsets, and the static marker RMS of the unscaled model,
of the scaled model before placement and after placement.

Scaled-model file (``scaled_model.json``)
-----------------------------------------
:func:`save_scaled_model` writes the *changes* relative to the source ``.osim``, from which
:func:`load_scaled_model` (``parse_osim(source)`` + :func:`apply_scaling`) rebuilds the model::

    {
      "format": "kneeflow.scaled_model", "format_version": 1,
      "source_model": {"path": ".../DM.osim", "sha256": "...", "skip_unsupported": false},
      "marker_set": null or {"path": ".../markers.xml", "sha256": "..."},
      "scale_factors": {"<body>": [sx, sy, sz], ...},           # every body scaled
      "mass_kg": 70.0 or null, "mass_distribution": "scale" | "preserve",
      "marker_offsets_m": {"<marker>": [dx, dy, dz], ...},     # body frame, added after scaling
      "body_masses_kg": {...},                                  # the result, for checking
      "report": {...}, "provenance": {...}
    }

Units: metres, kilograms, radians.
"""

from __future__ import annotations

import copy
import itertools
import json
import os
import warnings
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError
from .functions import LinearFunction, MultiplierFunction
from .inverse_kinematics import match_marker_names, normalize_marker_name, solve_ik
from .kinematics import body_transforms, marker_positions, path_point_positions, rigid_inverse
from .motion_io import MarkerTrajectories
from .osim import OsimModel, offset_matrix, parse_marker_set, parse_osim

__all__ = ["scale_model", "apply_scale_factors", "apply_scaling", "default_marker_pairs",
           "save_scaled_model", "load_scaled_model", "path_length", "SCALED_MODEL_FORMAT"]

SCALED_MODEL_FORMAT = "kneeflow.scaled_model"
_FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------------
# geometry helpers
# ---------------------------------------------------------------------------------------------

def _local_factors(R: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Scale factors along the axes of a frame with rotation ``R`` (in the body): |S r_k|."""
    return np.linalg.norm(s[:, None] * R, axis=0)


def _scale_vector_in_frame(R: np.ndarray, v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """A vector given in a frame (rotation ``R`` in the body), scaled in body axes: R^T S R v."""
    return R.T @ (s * (R @ v))


def _scale_inertia(inertia: np.ndarray, m_old: float, m_new: float, s: np.ndarray) -> np.ndarray:
    """Inertia (about the mass centre) after scaling the body by ``s`` and its mass to ``m_new``:
    the equivalent uniform ellipsoid's semi-axes are scaled along the principal axes."""
    I = np.asarray(inertia, dtype=float)
    if m_old <= 0 or not np.any(I):
        return I.copy()
    lam, V = np.linalg.eigh(0.5 * (I + I.T))
    a2 = 5.0 / (2.0 * m_old) * (lam.sum() - 2.0 * lam)
    if np.any(a2 < -1e-9 * max(abs(a2).max(), 1e-30)):
        g = float(np.prod(s)) ** (1.0 / 3.0)          # not an ellipsoid: uniform approximation
        return I * (m_new / m_old) * g * g
    a2 = np.maximum(a2, 0.0) * _local_factors(V, s) ** 2
    lam_new = m_new / 5.0 * (a2.sum() - a2)
    return V @ np.diag(lam_new) @ V.T


def path_length(model: OsimModel, path, q=None) -> float:
    """Straight-line length (m) through the active points of a geometry path (no wrapping)."""
    if not path.points:
        return float("nan")
    pts, active = path_point_positions(model, path, q)
    p = pts[active]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


# ---------------------------------------------------------------------------------------------
# applying scale factors
# ---------------------------------------------------------------------------------------------

def _factors_array(model: OsimModel, factors: Mapping[str, object]) -> dict[str, np.ndarray]:
    out = {}
    for body, f in factors.items():
        if body not in model.bodies:
            raise InputError(model.path, "scale factors", "names of bodies of the model", repr(body))
        arr = np.asarray(f, dtype=float).reshape(-1)
        if arr.size == 1:
            arr = np.repeat(arr, 3)
        if arr.size != 3 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise InputError(model.path, f"scale factors[{body!r}]", "one or three positive numbers", repr(f))
        out[body] = arr
    return out


def apply_scale_factors(model: OsimModel, factors: Mapping[str, object], mass_kg: float | None = None,
                        mass_distribution: str = "scale") -> tuple[OsimModel, dict]:
    """A scaled deep copy of ``model`` and the details (masses, muscle/ligament length ratios).

    ``factors``: ``{body: s or (sx, sy, sz)}`` in the body's axes; bodies not named keep their
    size (factor 1). See the module notes for what is scaled and how.
    """
    if mass_distribution not in ("scale", "preserve"):
        raise InputError(model.path, "mass_distribution", "'scale' or 'preserve'", repr(mass_distribution))
    fac = _factors_array(model, factors)
    one = np.ones(3)

    def sf(body):
        return fac.get(body, one)

    out = copy.deepcopy(model)
    # lengths before scaling (default pose)
    mt_before = {n: path_length(model, mu.path) for n, mu in model.muscles.items()}
    lig_before = {n: path_length(model, li.path) for n, li in model.ligaments.items()}

    # frames (bodies, ground and offset frames): translation in the body scaled
    new_T = {}
    for path, fr in model.frames.items():
        T = fr.transform.copy()
        T[:3, 3] = sf(fr.body) * T[:3, 3]
        new_T[path] = T
    for path, fr in out.frames.items():
        fr.transform = new_T[path]
        if fr.parent is not None:
            fr.offset = rigid_inverse(new_T[fr.parent]) @ new_T[path]
            fr.translation = fr.offset[:3, 3].copy()
    # joints: offsets and the translation functions that are not pure coordinates
    for name, j in out.joints.items():
        j.parent_offset = out.frames[j.parent_frame].transform.copy()
        j.child_offset = out.frames[j.child_frame].transform.copy()
        s_parent = sf(j.parent_body)
        for ax in j.axes[3:]:
            func = ax.function
            if isinstance(func, LinearFunction) and func.slope == 1.0 and func.intercept == 0.0:
                continue
            k = float(np.abs(ax.axis) @ s_parent)
            if k == 1.0:
                continue
            if isinstance(func, MultiplierFunction):
                ax.function = MultiplierFunction(function=func.function, scale=func.scale * k)
            else:
                ax.function = MultiplierFunction(function=func, scale=k)
    # markers
    for name, mk in out.markers.items():
        s = sf(mk.body)
        mk.location_in_body = s * mk.location_in_body
        mk.location = (rigid_inverse(out.frames[mk.frame].transform) @ np.append(mk.location_in_body, 1.0))[:3]

    # path points of muscles and ligaments
    def scale_path(path):
        for p in path.points:
            s = sf(p.body)
            R = p.frame_in_body[:3, :3]
            if p.type == "MovingPathPoint" and p.location_functions is not None:
                k = _local_factors(R, s)
                p.location_functions = tuple(
                    f if k[i] == 1.0 else (MultiplierFunction(function=f.function, scale=f.scale * k[i])
                                           if isinstance(f, MultiplierFunction)
                                           else MultiplierFunction(function=f, scale=float(k[i])))
                    for i, f in enumerate(p.location_functions))
            p.location = _scale_vector_in_frame(R, np.asarray(p.location, dtype=float), s)
            p.frame_in_body = out.frames[p.frame].transform.copy() if p.frame in out.frames else p.frame_in_body
    for mu in out.muscles.values():
        scale_path(mu.path)
    for li in out.ligaments.values():
        scale_path(li.path)
    # wrap objects
    for w in out.wrap_objects.values():
        s = sf(w.body)
        Rf = out.frames[w.frame].transform[:3, :3]
        w.translation = _scale_vector_in_frame(Rf, np.asarray(w.translation, dtype=float), s)
        w.transform = out.frames[w.frame].transform @ offset_matrix(w.translation, w.xyz_body_rotation)
        k = _local_factors(w.transform[:3, :3], s)
        d = dict(w.dimensions)
        if "radii" in d:
            d["radii"] = np.asarray(d["radii"], dtype=float) * k
        if w.type.startswith("WrapCylinder"):
            d["radius"] = float(d["radius"]) * float(k[:2].mean())
            if "length" in d:
                d["length"] = float(d["length"]) * float(k[2])
        elif w.type.startswith("WrapSphere"):
            d["radius"] = float(d["radius"]) * float(k.mean())
        elif w.type == "WrapTorus":
            d["inner_radius"] = float(d["inner_radius"]) * float(k[:2].mean())
            d["outer_radius"] = float(d["outer_radius"]) * float(k[:2].mean())
        w.dimensions = d
    # attached geometry and contact meshes
    for b in [out.ground, *out.bodies.values()]:
        for g in b.geometry:
            s = sf(g.body)
            R = out.frames[g.frame].transform[:3, :3] if g.frame in out.frames else np.eye(3)
            g.scale_factors = np.asarray(g.scale_factors, dtype=float) * _local_factors(R, s)
    for cm in out.contact_meshes.values():
        s = sf(cm.body)
        cm.transform = cm.transform.copy()
        cm.transform[:3, 3] = s * cm.transform[:3, 3]
        cm.scale_factors = np.asarray(cm.scale_factors, dtype=float) * _local_factors(cm.transform[:3, :3], s)
    for cg in out.contact_geometry.values():
        cg.transform = cg.transform.copy()
        cg.transform[:3, 3] = sf(cg.body) * cg.transform[:3, 3]

    # masses, mass centres, inertias
    old_mass = {n: float(b.mass) for n, b in model.bodies.items()}
    if mass_kg is not None:
        if not (np.isfinite(mass_kg) and mass_kg > 0):
            raise InputError(model.path, "mass_kg", "a positive subject mass in kg", repr(mass_kg))
        weight = {n: old_mass[n] * (float(np.prod(sf(n))) if mass_distribution == "scale" else 1.0)
                  for n in model.bodies}
        total = sum(weight.values())
        if not total > 0:
            raise InputError(model.path, "body masses", "a model with a positive total mass", "0")
        new_mass = {n: float(mass_kg) * weight[n] / total for n in model.bodies}
    else:
        new_mass = dict(old_mass)
    for n, b in out.bodies.items():
        s = sf(n)
        b.mass_center = s * np.asarray(b.mass_center, dtype=float)
        b.inertia = _scale_inertia(model.bodies[n].inertia, old_mass[n], new_mass[n], s)
        b.mass = new_mass[n]

    # muscle-tendon and ligament lengths
    ratios = {}
    for n, mu in out.muscles.items():
        after = path_length(out, mu.path)
        r = after / mt_before[n] if mt_before[n] and np.isfinite(mt_before[n]) and mt_before[n] > 0 else 1.0
        mu.optimal_fiber_length *= r
        mu.tendon_slack_length *= r
        ratios[n] = r
    lig_ratios = {}
    for n, li in out.ligaments.items():
        after = path_length(out, li.path)
        r = after / lig_before[n] if lig_before[n] and np.isfinite(lig_before[n]) and lig_before[n] > 0 else 1.0
        li.slack_length *= r
        lig_ratios[n] = r
    details = {
        "scale_factors": {n: sf(n).tolist() for n in model.bodies},
        "mass_kg": None if mass_kg is None else float(mass_kg),
        "mass_distribution": mass_distribution,
        "model_mass_kg": float(sum(old_mass.values())),
        "body_masses_kg": new_mass,
        "muscle_length_ratios": ratios,
        "ligament_length_ratios": lig_ratios,
    }
    return out, details


def _apply_marker_offsets(model: OsimModel, offsets: Mapping[str, object]) -> None:
    """Add body-frame offsets (m) to marker locations, in place."""
    for name, d in offsets.items():
        if name not in model.markers:
            raise InputError(model.path, "marker offsets", "names of markers of the model", repr(name))
        mk = model.markers[name]
        d = np.asarray(d, dtype=float).reshape(3)
        mk.location_in_body = mk.location_in_body + d
        mk.location = (rigid_inverse(model.frames[mk.frame].transform) @ np.append(mk.location_in_body, 1.0))[:3]


def apply_scaling(model: OsimModel, parameters: Mapping) -> OsimModel:
    """Rebuild a scaled model from the unscaled ``model`` and saved ``parameters``.

    ``parameters``: the content of ``scaled_model.json`` (or :attr:`OsimModel.scaling` of a
    model from :func:`scale_model`): scale factors, mass, mass distribution, marker offsets.
    The marker set named in the parameters, if any, must already be in ``model``
    (:func:`load_scaled_model` does that).
    """
    scaled, _ = apply_scale_factors(model, parameters.get("scale_factors", {}),
                                    mass_kg=parameters.get("mass_kg"),
                                    mass_distribution=parameters.get("mass_distribution", "scale"))
    _apply_marker_offsets(scaled, parameters.get("marker_offsets_m", {}))
    scaled.scaling = dict(parameters)
    return scaled


# ---------------------------------------------------------------------------------------------
# scale factors from a static trial
# ---------------------------------------------------------------------------------------------

def default_marker_pairs(model: OsimModel, present: Sequence[str] | None = None,
                         min_pair_distance_m: float = 0.05) -> dict[str, list[tuple[str, str]]]:
    """Per body: all pairs of its own markers at least ``min_pair_distance_m`` apart (model),
    optionally only among the markers ``present`` in the trial."""
    pairs: dict[str, list[tuple[str, str]]] = {}
    keep = set(present) if present is not None else None
    by_body: dict[str, list[str]] = {}
    for n, mk in model.markers.items():
        if mk.body == model.ground.name or (keep is not None and n not in keep):
            continue
        by_body.setdefault(mk.body, []).append(n)
    for body, names in by_body.items():
        for a, b in itertools.combinations(names, 2):
            d = np.linalg.norm(model.markers[a].location_in_body - model.markers[b].location_in_body)
            if d >= min_pair_distance_m:
                pairs.setdefault(body, []).append((a, b))
    return pairs


def _window(static: MarkerTrajectories, frame_window) -> np.ndarray:
    if frame_window is None:
        return np.arange(static.n_frames)
    if isinstance(frame_window, slice):
        return np.arange(static.n_frames)[frame_window]
    t0, t1 = (float(v) for v in frame_window)
    idx = np.nonzero((static.time_s >= t0 - 1e-9) & (static.time_s <= t1 + 1e-9))[0]
    if idx.size == 0:
        raise InputError(static.source, "frame_window", f"a time window inside the trial "
                         f"[{static.time_s[0]:g}, {static.time_s[-1]:g}] s", f"[{t0:g}, {t1:g}]")
    return idx


def _tree_neighbours(model: OsimModel) -> dict[str, list[str]]:
    """Body -> [parent, children...] over the joint tree (ground excluded)."""
    nb: dict[str, list[str]] = {b: [] for b in model.bodies}
    for j in model.joints.values():
        inboard, outboard = (j.parent_body, j.child_body) if not j.reversed else (j.child_body, j.parent_body)
        if outboard in nb and inboard in nb:
            nb[outboard].insert(0, inboard)      # parent first
            nb[inboard].append(outboard)
    return nb


def scale_model(model: OsimModel, static: MarkerTrajectories, frame_window=None,
                marker_pairs: Mapping[str, Sequence[tuple[str, str]]] | None = None,
                mass_kg: float | None = None, *, segments: Mapping[str, Sequence[str]] | None = None,
                manual_scale: Mapping[str, object] | None = None, min_pair_distance_m: float = 0.05,
                model_pose: str = "default", mass_distribution: str = "scale",
                place_markers: bool = True, max_marker_offset_m: float = 0.015,
                placement_iterations: int = 2, marker_set: str | os.PathLike | None = None,
                ik_options: Mapping | None = None) -> tuple[OsimModel, dict]:
    """Scale ``model`` to a subject from a static trial (see the module notes).

    Parameters
    ----------
    static : static (quiet standing) marker trajectories, metres.
    frame_window : ``(t0, t1)`` seconds (or a slice of frames) of the quiet window; None: all.
    marker_pairs : ``{segment: [(marker_a, marker_b), ...]}``; a segment is a body name, or a key
        of ``segments`` naming several bodies. Default: :func:`default_marker_pairs` over the
        markers present in the window (and not weighted 0 in ``ik_options["weights"]``).
    mass_kg : subject mass; None keeps the model's masses.
    manual_scale : ``{body: s or (sx, sy, sz)}`` used as given (overrides measurements).
    model_pose : ``"default"`` (OpenSim) or ``"static"`` (model distances at the IK pose of the
        unscaled model, better for pairs across joints).
    marker_set : a stand-alone marker set file replacing the model's markers (recorded in the
        parameters so :func:`load_scaled_model` rebuilds the same model).
    ik_options : keyword arguments of :func:`~kneeflow.ms.inverse_kinematics.solve_ik`
        (weights, locked coordinates, allow_missing_markers, ...).
    Returns the scaled model (its ``scaling`` attribute holds the parameters for
    :func:`save_scaled_model`) and the report.
    """
    ik_options = dict(ik_options or {})
    base = copy.deepcopy(model)
    marker_set_info = None
    if marker_set is not None:
        base.markers = parse_marker_set(marker_set, base)
        marker_set_info = {"path": str(marker_set), "sha256": _sha256(marker_set)}
    idx = _window(static, frame_window)
    window = static.positions_m[idx]                                    # (k, m, 3)
    mapping, missing, _ = match_marker_names(list(base.markers), static.names)
    col = {n: static.names.index(mapping[n]) for n in mapping}
    present = [n for n in col if np.isfinite(window[:, col[n]]).all(axis=1).any()]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)                   # all-NaN columns
        mean_pos = np.nanmean(window, axis=0)                              # (m, 3)
    static_mean = MarkerTrajectories(time_s=[float(static.time_s[idx].mean())], names=list(static.names),
                                     positions_m=mean_pos[None], rate_hz=static.rate_hz,
                                     source=static.source, units_in_file=static.units_in_file,
                                     all_zero_markers=list(static.all_zero_markers))
    ik_kw = dict(allow_missing_markers=True)
    ik_kw.update(ik_options)

    # model marker positions for the pair distances
    names_all = list(base.markers)
    if model_pose == "static":
        r0 = solve_ik(base, static_mean, **ik_kw)
        X_model = marker_positions(base, r0.q[0])
    elif model_pose == "default":
        X_model = marker_positions(base)
    else:
        raise InputError(None, "model_pose", "'default' or 'static'", repr(model_pose))
    pos_model = {n: X_model[i] for i, n in enumerate(names_all)}

    # pairs
    seg_bodies = {k: list(v) for k, v in (segments or {}).items()}
    if marker_pairs is None:
        # markers the IK weights out (weight 0) are left out of the default pairs too
        zero = {normalize_marker_name(k) for k, v in (ik_kw.get("weights") or {}).items() if not v > 0}
        usable = [n for n in present if normalize_marker_name(n) not in zero]
        marker_pairs = default_marker_pairs(base, usable, min_pair_distance_m)
    measurements = {}
    factors: dict[str, np.ndarray] = {}
    notes = []
    for seg, pairs in marker_pairs.items():
        bodies = seg_bodies.get(seg, [seg])
        bad = [b for b in bodies if b not in base.bodies]
        if bad:
            raise InputError(None, f"marker_pairs[{seg!r}]", "a body of the model or a key of segments",
                             ", ".join(bad))
        rows, ratios = [], []
        for a, b in pairs:
            for n in (a, b):
                if n not in base.markers:
                    raise InputError(None, f"marker_pairs[{seg!r}]", "markers of the model", repr(n))
            if a not in col or b not in col:
                notes.append(f"{seg}: pair {a}-{b} skipped (marker not in the trial)")
                continue
            d = np.linalg.norm(window[:, col[a]] - window[:, col[b]], axis=1)
            d = d[np.isfinite(d)]
            dm = float(np.linalg.norm(pos_model[a] - pos_model[b]))
            if d.size == 0 or dm <= 0:
                notes.append(f"{seg}: pair {a}-{b} skipped (no frame with both markers)")
                continue
            ratio = float(d.mean()) / dm
            ratios.append(ratio)
            rows.append({"markers": [a, b], "model_distance_m": dm, "measured_distance_m": float(d.mean()),
                         "measured_sd_m": float(d.std()), "ratio": ratio, "n_frames": int(d.size)})
        if ratios:
            f = float(np.mean(ratios))
            measurements[seg] = {"bodies": bodies, "pairs": rows, "scale_factor": f,
                                 "ratio_sd": float(np.std(ratios))}
            for b in bodies:
                factors[b] = np.full(3, f)
    for b, f in (manual_scale or {}).items():
        factors[b] = _factors_array(base, {b: f})[b]
    # bodies without a factor: nearest measured body in the tree (parent side first)
    inherited = {}
    nb = _tree_neighbours(base)
    measured = set(factors)
    for b in base.bodies:
        if b in factors:
            continue
        seen, frontier, src = {b}, [b], None
        while frontier and src is None:
            nxt = []
            for x in frontier:
                for y in nb.get(x, []):
                    if y in seen:
                        continue
                    if y in measured:
                        src = y
                        break
                    seen.add(y)
                    nxt.append(y)
                if src is not None:
                    break
            frontier = nxt
        if src is not None:
            factors[b] = factors[src].copy()
            inherited[b] = src
        else:
            factors[b] = np.ones(3)
            inherited[b] = None
    scaled, details = apply_scale_factors(base, factors, mass_kg=mass_kg, mass_distribution=mass_distribution)

    # static marker errors before scaling and before placement
    r_unscaled = solve_ik(base, static_mean, **ik_kw)
    r_scaled = solve_ik(scaled, static_mean, **ik_kw)
    offsets = {n: np.zeros(3) for n in scaled.markers}
    base_loc = {n: mk.location_in_body.copy() for n, mk in scaled.markers.items()}
    r_final = r_scaled
    clipped = set()
    if place_markers:
        for _ in range(max(1, int(placement_iterations))):
            poses = body_transforms(scaled, r_final.q[0])
            for j, n in enumerate(r_final.marker_names):
                mk = scaled.markers[n]
                if mk.fixed:
                    continue
                meas = r_final.measured_positions[0, j]
                if not np.all(np.isfinite(meas)):
                    continue
                x = r_final.model_positions[0, j]
                R = poses[mk.body][:3, :3]
                want = offsets[n] + R.T @ (meas - x)
                new = np.clip(want, -max_marker_offset_m, max_marker_offset_m)
                if np.any(np.abs(want) > max_marker_offset_m + 1e-12):
                    clipped.add(n)
                offsets[n] = new
                mk.location_in_body = base_loc[n] + new
                mk.location = (rigid_inverse(scaled.frames[mk.frame].transform) @ np.append(mk.location_in_body, 1.0))[:3]
            r_final = solve_ik(scaled, static_mean, **ik_kw)
    offsets = {n: v for n, v in offsets.items() if np.any(v != 0.0)}

    params = {
        "format": SCALED_MODEL_FORMAT, "format_version": _FORMAT_VERSION,
        "source_model": {"path": str(model.path), "sha256": _sha256(model.path) if _is_file(model.path) else None,
                         "skip_unsupported": bool(model.skipped)},
        "marker_set": marker_set_info,
        "scale_factors": {n: factors[n].tolist() for n in base.bodies},
        "mass_kg": None if mass_kg is None else float(mass_kg),
        "mass_distribution": mass_distribution,
        "marker_offsets_m": {n: v.tolist() for n, v in offsets.items()},
        "body_masses_kg": details["body_masses_kg"],
    }
    report = {
        "static_trial": static.source,
        "frame_window_s": [float(static.time_s[idx[0]]), float(static.time_s[idx[-1]])],
        "n_window_frames": int(idx.size),
        "scale_factors": {n: factors[n].tolist() for n in base.bodies},
        "measurements": measurements,
        "inherited": inherited,
        "manual_scale": {b: _factors_array(base, {b: f})[b].tolist() for b, f in (manual_scale or {}).items()},
        "model_pose_for_distances": model_pose,
        "mass": {"subject_mass_kg": params["mass_kg"], "model_mass_kg": details["model_mass_kg"],
                 "scaled_total_kg": float(sum(details["body_masses_kg"].values())),
                 "distribution": mass_distribution, "body_masses_kg": details["body_masses_kg"]},
        "muscle_length_ratios": details["muscle_length_ratios"],
        "ligament_length_ratios": details["ligament_length_ratios"],
        "marker_offsets_m": params["marker_offsets_m"],
        "marker_offsets_at_limit": sorted(clipped),
        "max_marker_offset_m": max_marker_offset_m,
        "static_pose": dict(zip(r_final.coordinate_names, r_final.q[0].tolist())),
        "rms_unscaled_m": float(r_unscaled.marker_rms[0]),
        "rms_before_placement_m": float(r_scaled.marker_rms[0]),
        "rms_after_m": float(r_final.marker_rms[0]),
        "max_error_after_m": float(r_final.marker_max[0]),
        "per_marker_error_after_m": {n: float(r_final.marker_error[0, j]) for j, n in enumerate(r_final.marker_names)},
        "model_markers_not_in_trial": missing,
        "notes": notes,
    }
    scaled.scaling = params
    return scaled, report


# ---------------------------------------------------------------------------------------------
# scaled_model.json
# ---------------------------------------------------------------------------------------------

def _is_file(path) -> bool:
    try:
        return bool(path) and Path(path).is_file()
    except (OSError, TypeError):
        return False


def _sha256(path) -> str:
    from ..provenance import sha256_file
    return sha256_file(path)


def save_scaled_model(model: OsimModel, path, parameters: Mapping | None = None, report: Mapping | None = None,
                      config: Mapping | None = None) -> Path:
    """Write ``scaled_model.json``: the scaling parameters of ``model`` (from :func:`scale_model`
    or :func:`apply_scaling`, or given as ``parameters``) with provenance; atomic write."""
    from ..provenance import provenance, write_json
    params = dict(parameters if parameters is not None else getattr(model, "scaling", None) or {})
    if not params.get("scale_factors"):
        raise InputError(path, "scaling parameters", "a model returned by scale_model/apply_scaling "
                         "(or parameters with scale_factors)", "none")
    params.setdefault("format", SCALED_MODEL_FORMAT)
    params.setdefault("format_version", _FORMAT_VERSION)
    payload = dict(params)
    if report is not None:
        payload["report"] = dict(report)
    inputs = {"source_model": params.get("source_model", {}).get("path")}
    if params.get("marker_set"):
        inputs["marker_set"] = params["marker_set"].get("path")
    payload["provenance"] = provenance(config, {k: v for k, v in inputs.items() if v and _is_file(v)})
    return write_json(path, payload)


def _recorded_file(json_path: Path, record: dict) -> Path:
    """The file a ``scaled_model.json`` records (``record``: its ``path`` and ``sha256``). A
    relative path is relative to the folder the stage ran in (the workflow's root), which need not
    be the current one: it is looked up there, then under each folder above the JSON (the first
    with a file of the recorded checksum, else the first that exists; as recorded when none)."""
    recorded = Path(record.get("path", ""))
    if recorded.is_absolute() or not str(recorded):
        return recorded
    candidates = [recorded] + [folder / recorded for folder in Path(json_path).resolve().parents]
    existing = [c for c in candidates if c.is_file()]
    checksum = record.get("sha256")
    matching = [c for c in existing if checksum and _sha256(c) == checksum]
    return (matching or existing or [recorded])[0]


def load_scaled_model(path, source: str | os.PathLike | None = None, check_checksum: bool = True
                      ) -> tuple[OsimModel, dict]:
    """Rebuild the scaled model of a ``scaled_model.json``: ``parse_osim(source)`` + marker set +
    :func:`apply_scaling`. ``source`` overrides the stored source path (e.g. a moved file).
    Returns ``(model, parameters)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file", "an existing scaled_model.json", "no such file")
    try:
        params = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(path, "JSON", "well-formed JSON", str(exc)) from None
    if params.get("format") != SCALED_MODEL_FORMAT:
        raise InputError(path, "format", repr(SCALED_MODEL_FORMAT), repr(params.get("format")))
    if int(params.get("format_version", 0)) > _FORMAT_VERSION:
        raise InputError(path, "format_version", f"<= {_FORMAT_VERSION}", repr(params.get("format_version")))
    src_info = params.get("source_model") or {}
    src = Path(source) if source is not None else _recorded_file(path, src_info)
    if not src.is_file():
        raise InputError(path, "source_model.path", "the source .osim file", f"{src} (not found)")
    if check_checksum and src_info.get("sha256") and _sha256(src) != src_info["sha256"]:
        raise InputError(path, "source_model.sha256", f"the checksum of {src}", "a different file")
    model = parse_osim(src, skip_unsupported=bool(src_info.get("skip_unsupported", False)))
    ms = params.get("marker_set")
    if ms:
        ms_path = _recorded_file(path, ms)
        if not ms_path.is_file():
            raise InputError(path, "marker_set.path", "the marker set file", f"{ms_path} (not found)")
        if check_checksum and ms.get("sha256") and _sha256(ms_path) != ms["sha256"]:
            raise InputError(path, "marker_set.sha256", f"the checksum of {ms_path}", "a different file")
        model.markers = parse_marker_set(ms_path, model)
    for key in ("scale_factors", "marker_offsets_m"):
        if not isinstance(params.get(key, {}), dict):
            raise InputError(path, key, "an object", type(params.get(key)).__name__)
    return apply_scaling(model, params), params
