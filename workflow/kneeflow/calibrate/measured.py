"""Measured knee kinematics for calibration: Grood & Suntay coordinates over a trial.

Two readers, one result (:class:`MeasuredKinematics`, SI units: s, rad, m):

* :func:`read_kinematics_csv`: a CSV with a ``time_s`` column (optional) and Grood & Suntay columns
  named as the knee stage writes them, ``tf_<coordinate>`` and optionally ``pf_<coordinate>``
  (:data:`kneeflow.knee.kinematics.GS_COLUMNS`: ``flexion_rad``, ``adduction_rad``,
  ``internal_rotation_rad``, ``lateral_translation_m``, ``anterior_translation_m``,
  ``superior_translation_m``); ``tf_flexion_rad`` is required, the others are whatever was measured.
  Columns in degrees or millimetres (``_deg``, ``_mm``) are converted.
* :func:`read_body_transforms`: an OpenSim storage table of body poses, ``<body>_T11`` ...
  ``<body>_T44`` (row-major 4x4 homogeneous transforms of each body frame in a common frame,
  metres), as ``../shared/data/lenhart2015/dynamic_mri/*_body_transformations.sto``. The bodies are
  the knee model's (femur, tibia, patella: the measured bones registered to the model's bone
  frames), so the Grood & Suntay coordinates follow from the relative poses and the knee joints'
  frames exactly as the model computes its own (:meth:`kneeflow.knee.model.KneeModel.grood_suntay`).
* :func:`read_implant_poses`: a storage table of the femoral component's pose relative to the
  tibial component (fluoroscopic implant kinematics, as
  ``../shared/data/grand_challenge_DM/fluoroscopy/Fluoroscopic_Gait_Data.sto``): three
  translations and three body-fixed X-Y-Z angles per frame, converted through the components'
  frames in the model into the model's Grood & Suntay coordinates.

Every input problem is an :class:`~kneeflow.errors.InputError` naming the file, the column and
what was expected (missing columns, non-finite values, transforms that are not rigid, values
outside physical ranges that betray wrong units).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..knee.kinematics import GS_COLUMNS, grood_suntay_coordinates
from ..tables import read_csv_table

#: largest plausible magnitudes: rotations (rad), translations (m) of a knee joint coordinate
MAX_ROTATION_RAD = np.deg2rad(180.0)
MAX_TRANSLATION_M = 0.2


@dataclass
class MeasuredKinematics:
    """Grood & Suntay coordinates over a trial: ``time_s`` (n,), ``tibiofemoral`` and
    ``patellofemoral`` {GS column name: (n,) values} (only the measured ones; SI), ``source``."""

    time_s: np.ndarray
    tibiofemoral: dict[str, np.ndarray]
    patellofemoral: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def flexion_rad(self) -> np.ndarray:
        return self.tibiofemoral["flexion_rad"]

    @property
    def n_frames(self) -> int:
        return int(len(self.time_s))

    def table(self) -> pd.DataFrame:
        """``time_s``, ``tf_*`` and ``pf_*`` columns (the knee stage's naming)."""
        data = {"time_s": self.time_s}
        data.update({f"tf_{k}": v for k, v in self.tibiofemoral.items()})
        data.update({f"pf_{k}": v for k, v in self.patellofemoral.items()})
        return pd.DataFrame(data)


#: the largest |translation| (mm) of a measured trial's _mm columns is above this: a knee's
#: Grood & Suntay translations over a trial never all stay within 0.1 mm (the demo's reach 27 mm)
MIN_LARGEST_TRANSLATION_MM = 0.1


#: a column's unit suffix -> (unit, SI per unit) for messages in the file's own unit
_SHOWN_UNITS = {"_deg": ("deg", np.pi / 180.0), "_mm": ("mm", 1e-3)}


def _check_range(path, name: str, values: np.ndarray, column: str | None = None,
                 first_line: int | None = None) -> None:
    """Finite values (SI: rad, m) within the range of the knee coordinate ``name`` (``tf_flexion_rad``,
    ...). The message names ``column`` as the file has it (default ``name``), in its own unit
    (``_deg``, ``_mm``); ``first_line``: the file line of the first frame, for the message (else
    the frame number)."""
    column = column or name
    if not np.all(np.isfinite(values)):
        bad = np.flatnonzero(~np.isfinite(values))
        where = f"line {int(bad[0]) + first_line}" if first_line else f"frame {int(bad[0]) + 1}"
        raise InputError(path, f"column {column}", "finite values in every frame",
                         f"{len(bad)} missing or non-finite (first at {where})")
    limit, unit = (MAX_ROTATION_RAD, "rad") if name.endswith("_rad") else (MAX_TRANSLATION_M, "m")
    unit, scale = next((shown for suffix, shown in _SHOWN_UNITS.items() if column.endswith(suffix)), (unit, 1.0))
    worst = float(np.max(np.abs(values))) if len(values) else 0.0
    if worst > limit:
        raise InputError(path, f"column {column}", f"|values| <= {limit / scale:g} {unit} (a knee joint coordinate "
                         f"in {unit}; wrong units?)", f"{worst / scale:.4g}")


def read_kinematics_csv(path: str | os.PathLike) -> MeasuredKinematics:
    """Measured kinematics from a CSV of Grood & Suntay columns (see the module docstring)."""
    path = Path(path)
    frame = read_csv_table(path, "measured kinematics")
    if len(frame) < 2:
        raise InputError(path, "measured kinematics", "at least two rows of measured kinematics",
                         f"{len(frame)} row(s)")
    joints: dict[str, dict[str, np.ndarray]] = {"tf": {}, "pf": {}}
    largest_mm: dict[str, float] = {}       # |translation| (mm) of each _mm column
    for column in frame.columns:
        prefix, _, rest = str(column).partition("_")
        if prefix not in joints or not rest:
            continue
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(float)
        for suffix, scale, unit in (("_deg", np.pi / 180.0, "_rad"), ("_mm", 1e-3, "_m")):
            if rest.endswith(suffix):
                rest, values = rest[: -len(suffix)] + unit, values * scale
        if rest not in GS_COLUMNS:
            raise InputError(path, f"column {column}", "a Grood & Suntay coordinate: tf_ or pf_ followed by "
                             + ", ".join(GS_COLUMNS) + " (or _deg / _mm)", "unknown name")
        _check_range(path, f"{prefix}_{rest}", values, str(column), first_line=2)
        joints[prefix][rest] = values
        if str(column).endswith("_translation_mm"):
            largest_mm[str(column)] = float(np.max(np.abs(values))) * 1e3
    # columns of exact zeros are filler (no measurement of that DOF), not a unit mix-up
    if largest_mm and 0.0 < max(largest_mm.values()) < MIN_LARGEST_TRANSLATION_MM:
        raise InputError(path, f"columns {', '.join(largest_mm)}", "translations in millimetres (a knee's over a "
                         f"trial reach more than {MIN_LARGEST_TRANSLATION_MM:g} mm)",
                         f"all within {max(largest_mm.values()):.3g}: are they in metres (use _m columns)?")
    if "flexion_rad" not in joints["tf"]:
        raise InputError(path, "knee flexion column", "the measured knee flexion, tf_flexion_deg or tf_flexion_rad",
                         f"columns: {', '.join(map(str, frame.columns))}")
    if len(joints["tf"]) < 2:
        raise InputError(path, "measured kinematics", "flexion and at least one measured secondary coordinate",
                         "flexion only")
    n = len(frame)
    if "time_s" in frame.columns:
        time_s = pd.to_numeric(frame["time_s"], errors="coerce").to_numpy(float)
        if not np.all(np.isfinite(time_s)) or np.any(np.diff(time_s) <= 0):
            raise InputError(path, "column time_s", "finite, increasing times (s)", "not increasing or missing")
    else:
        time_s = np.arange(n, dtype=float)
    return MeasuredKinematics(time_s, joints["tf"], joints["pf"], str(path))


def _transforms(path, table, body: str) -> np.ndarray:
    names = [f"{body}_T{i}{j}" for i in range(1, 5) for j in range(1, 5)]
    missing = [c for c in names if c not in table.columns]
    if missing:
        raise InputError(path, f"columns {body}_T11..{body}_T44", f"the 4x4 pose of the model body {body!r}",
                         f"missing {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
    T = np.stack([table.column(c) for c in names], axis=1).reshape(-1, 4, 4)
    if not np.all(np.isfinite(T)):
        row = int(np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))[0])
        raise InputError(path, f"columns {body}_T..", "finite transforms in every frame", f"non-finite at row {row + 1}")
    R = T[:, :3, :3]
    error = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    if error.max() > 1e-4 or np.abs(np.linalg.det(R) - 1).max() > 1e-4 or np.abs(T[:, 3] - [0, 0, 0, 1]).max() > 1e-9:
        row = int(np.argmax(error))
        raise InputError(path, f"columns {body}_T..", "rigid transforms (orthonormal rotation, last row 0 0 0 1)",
                         f"not rigid at row {row + 1} (|R'R - I| = {error[row]:.2g})")
    if np.abs(T[:, :3, 3]).max() > 10.0:
        raise InputError(path, f"columns {body}_T14..T34", "translations in metres", "values above 10 (millimetres?)")
    return T


def _pose_table(path: Path, what: str):
    from ..ms.motion_io import read_storage

    if not path.is_file():
        raise InputError(path, what, "an existing OpenSim storage (.sto) file", "no such file")
    return read_storage(path)


def read_body_poses(path: str | os.PathLike, bodies) -> dict[str, np.ndarray]:
    """Ground poses (n, 4, 4; m) of ``bodies`` per frame from an OpenSim body-transform table
    (columns ``<body>_T11`` .. ``<body>_T44``), checked as in :func:`read_body_transforms`."""
    path = Path(path)
    table = _pose_table(path, "body transforms")
    return {body: _transforms(path, table, body) for body in bodies}


def read_body_transforms(path: str | os.PathLike, knee) -> MeasuredKinematics:
    """Measured kinematics from a table of body poses (see the module docstring) for ``knee``
    (a :class:`~kneeflow.knee.model.KneeModel`: its femur, tibia and patella bodies and GS frames)."""
    path = Path(path)
    table = _pose_table(path, "measured kinematics")
    femur = _transforms(path, table, knee.femur) @ knee.femur_frame
    tibia = _transforms(path, table, knee.tibia) @ knee.tibia_frame
    tf = grood_suntay_coordinates(femur, tibia, side=knee.side).as_array()
    out_tf = {c: tf[:, k] for k, c in enumerate(GS_COLUMNS)}
    out_pf = {}
    if any(c.startswith(f"{knee.patella}_T") for c in table.columns):
        patella = _transforms(path, table, knee.patella) @ knee.patella_frame
        pf = grood_suntay_coordinates(femur, patella, side=knee.side).as_array()
        out_pf = {c: pf[:, k] for k, c in enumerate(GS_COLUMNS)}
    for prefix, joint in (("tf", out_tf), ("pf", out_pf)):
        for c, v in joint.items():
            _check_range(path, f"{prefix}_{c}", v)
    measured = MeasuredKinematics(table.time_s, out_tf, out_pf, str(path))
    measured.warnings = implausible_patellar_motion(measured)
    return measured


#: the columns of ``Fluoroscopic_Gait_Data.sto`` (Grand Challenge subject DM) as they are: the
#: original headers xtrans ytrans ztrans, xrot yrot zrot renamed by a converter (so the column
#: named ``knee_rot_r`` is the z angle, the flexion; ``knee_add_r`` the y angle, internal-external
#: rotation; ``knee_flex_r`` the x angle, varus-valgus), translations in m, angles in rad
DM_FLUOROSCOPY_COLUMNS = (("knee_ant_r", "knee_sup_r", "knee_lat_r"), ("knee_flex_r", "knee_add_r", "knee_rot_r"))


def read_implant_poses(path: str | os.PathLike, knee, femoral_frame: str = "femur_implant",
                       tibial_frame: str = "tibia_implant",
                       columns: tuple = DM_FLUOROSCOPY_COLUMNS) -> MeasuredKinematics:
    """Measured tibiofemoral kinematics from implant-component poses (fluoroscopy).

    Each row of the storage table at ``path`` is the pose of the femoral component (the model
    frame ``femoral_frame``, a ``PhysicalOffsetFrame`` on the femur) in the tibial component's
    frame (``tibial_frame``, on the tibia): translation = ``columns[0]`` (x, y, z of the femoral
    component's origin, m), rotation R = Rx(a) Ry(b) Rz(c) with (a, b, c) = ``columns[1]`` (rad,
    body-fixed X-Y-Z as OpenSim's ``orientation``). The femur-in-tibia pose of the bodies is then
    F_tib T inv(F_fem) (F: the frames' poses in their bodies), and the Grood & Suntay coordinates
    follow from the knee's GS frames as the model computes its own. ``time_s`` is the table's
    independent column as it is (for DM: percent of the gait cycle)."""
    from ..ms.motion_io import read_storage
    from ..ms.osim import euler_xyz_matrix

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "implant kinematics", "an existing OpenSim storage (.sto) file", "no such file")
    table = read_storage(path)
    missing = [c for group in columns for c in group if c not in table.columns]
    if missing:
        raise InputError(path, f"columns {', '.join(missing)}", "the femoral component's translation (m) and "
                         "X-Y-Z angles (rad) in the tibial component's frame", "missing")
    frames = {}
    for name, body in ((femoral_frame, knee.femur), (tibial_frame, knee.tibia)):
        found = [f for f in knee.osim.frames.values() if f.name == name and f.body == body]
        if not found:
            raise InputError(knee.source or None, f"frame {name}",
                             f"a PhysicalOffsetFrame {name!r} on {body}", "missing in the model")
        frames[name] = found[0].transform
    translation = np.stack([table.column(c) for c in columns[0]], axis=1)
    angles = np.stack([table.column(c) for c in columns[1]], axis=1)
    if np.abs(translation).max() > MAX_TRANSLATION_M:
        raise InputError(path, f"columns {', '.join(columns[0])}", "translations in metres",
                         f"up to {np.abs(translation).max():.4g} (millimetres?)")
    if np.abs(angles).max() > np.pi:
        raise InputError(path, f"columns {', '.join(columns[1])}", "angles in radians",
                         f"up to {np.abs(angles).max():.4g} (degrees?)")
    relative = np.tile(np.eye(4), (len(translation), 1, 1))
    relative[:, :3, :3] = np.stack([euler_xyz_matrix(a) for a in angles])
    relative[:, :3, 3] = translation
    femur_in_tibia = frames[tibial_frame] @ relative @ np.linalg.inv(frames[femoral_frame])
    femur = np.broadcast_to(knee.femur_frame, femur_in_tibia.shape)
    tibia = np.linalg.inv(femur_in_tibia) @ knee.tibia_frame
    tf = grood_suntay_coordinates(femur, tibia, side=knee.side).as_array()
    out_tf = {c: tf[:, k] for k, c in enumerate(GS_COLUMNS)}
    for c, v in out_tf.items():
        _check_range(path, f"tf_{c}", v)
    return MeasuredKinematics(table.time_s, out_tf, {}, str(path))


#: beyond these the patellar record is not a patella tracking its groove (a registration failure)
PATELLAR_LIMITS = {"adduction_rad": np.deg2rad(30.0), "internal_rotation_rad": np.deg2rad(30.0),
                   "lateral_translation_m": 0.02}


def implausible_patellar_motion(measured: MeasuredKinematics) -> list[str]:
    """Warnings for patellofemoral coordinates outside what a patella in its groove does (tilt or
    spin beyond 30 deg, shift beyond 20 mm): such frames should not enter an objective."""
    out = []
    for name, limit in PATELLAR_LIMITS.items():
        values = measured.patellofemoral.get(name)
        if values is None:
            continue
        bad = np.flatnonzero(np.abs(values) > limit)
        if len(bad):
            unit, scale = ("deg", np.rad2deg(1.0)) if name.endswith("_rad") else ("mm", 1e3)
            out.append(f"{measured.source}: pf_{name} beyond {limit * scale:g} {unit} in {len(bad)} of "
                       f"{measured.n_frames} frames (up to {np.abs(values).max() * scale:.0f} {unit}): an implausible "
                       "patellar record; leave patellofemoral coordinates out of the objective")
    return out


def read_measured_kinematics(path: str | os.PathLike, knee=None) -> MeasuredKinematics:
    """:func:`read_kinematics_csv` for ``.csv``, :func:`read_body_transforms` for ``.sto``/``.mot``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return read_kinematics_csv(path)
    if suffix in (".sto", ".mot"):
        if knee is None:
            raise InputError(path, "measured kinematics", "a knee model to register the body transforms to")
        return read_body_transforms(path, knee)
    raise InputError(path, "measured kinematics", "a .csv of Grood & Suntay columns or an OpenSim .sto of body "
                     "transforms", suffix or "no extension")
