#!/usr/bin/env python
"""Reference results from OpenSim 4.6 for the musculoskeletal benchmarks.

Runs OpenSim's own tools on the two public OpenSim-JAM models of ``../shared/data``
(subject DM of the knee grand challenge, and the Lenhart 2015 healthy knee) and stores what
the project's musculoskeletal stage must reproduce:

a. default coordinate values and every body's (and offset frame's) ground transform;
b. inverse kinematics (InverseKinematicsTool), coordinates and marker errors per frame;
c. inverse dynamics (InverseDynamicsTool) with the trial's external loads;
d. muscle-tendon lengths and moment arms at >= 200 poses spread over the IK trajectory;
e. static optimisation (AnalyzeTool + StaticOptimization) with the model's reserve actuators
   (those of coordinates no muscle spans rescaled, see ``scale_unspanned_reserves``), converged
   to 1e-6 (``--so-convergence``; OpenSim's default 1e-4 stops short of the optimum);
f. wall-clock timings of each step on this machine.

OpenSim is NOT a dependency of the project: run this with the separate virtualenv

    python3 -m venv .venv-opensim
    .venv-opensim/bin/pip install opensim==4.6 numpy
    .venv-opensim/bin/python benchmarks/opensim_reference.py --model dm \
        --out benchmarks/results/opensim_dm.npz

It writes ``<out>.npz`` (arrays), ``<out>.json`` (summary: settings, model edits, timings,
failures, provenance) and keeps OpenSim's own files (edited models, setup XML, .mot/.sto
results, OpenSim log) in ``<out stem>_files/``.

Model edits (on temporary copies; the shared data are read-only and never changed):
* the OpenSim-JAM plugin elements ``Smith2018ArticularContactForce`` (forces) and
  ``Smith2018ContactMesh`` (contact geometry) are removed, so stock OpenSim loads the model;
* the knee secondary coordinates (knee_add/rot/tx/ty/tz_r), every pf_r coordinate and the
  left-side equivalents (knee_l coordinates other than knee_flex_l, every pf_l coordinate) are
  LOCKED at their default values: skin markers cannot resolve them;
* for inverse dynamics and static optimisation the ``Blankevoort1991Ligament`` forces are
  removed as well (with them OpenSim's SO on DM gave ~12 kN patellar-tendon force and failed at
  about half the frames);
* DM only: the external-loads file names a data file ``DM_ngait_tmf_slow1_grf_filt.sto`` that
  is not in the data set; the copy points at ``DM_ngait_tmf_slow1_grf.sto`` (the data README
  says the treadmill GRF files are the filtered versions).

Conventions: SI units (m, rad, N, N m); moment arms are OpenSim's (r = -dL/dq);
arrays are float64; names are stored as unicode arrays next to the arrays they label.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

try:
    import opensim as osim
except ImportError as exc:  # pragma: no cover - environment problem, reported clearly
    sys.exit(
        "opensim_reference.py needs the OpenSim 4.6 Python package, which is not a project "
        "dependency. Create the separate environment: python3 -m venv .venv-opensim && "
        f".venv-opensim/bin/pip install opensim==4.6 numpy  (import failed: {exc})"
    )

HERE = Path(__file__).resolve().parent
DATA = Path(os.environ.get("KNEEFLOW_SHARED_DATA", HERE.parent.parent / "shared" / "data"))

JAM_ELEMENTS = ("Smith2018ArticularContactForce", "Smith2018ContactMesh")
LIGAMENT_ELEMENT = "Blankevoort1991Ligament"
KNEE_SECONDARY_R = ("knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r")
QUADRICEPS = ("vasint_r", "vaslat_r", "vasmed_r", "recfem_r")
VASTI = ("vasint_r", "vaslat_r", "vasmed_r")

MODELS = {
    "dm": dict(
        osim="grand_challenge_DM/DM.osim",
        trc="grand_challenge_DM/motion/DM_ngait_tmf_slow1.trc",
        grf="grand_challenge_DM/motion/DM_ngait_tmf_slow1_grf.sto",
        external_loads="grand_challenge_DM/motion/DM_ngait_tmf_slow1_external_loads.xml",
        reserves="grand_challenge_DM/DM_reserve_actuators.xml",
    ),
    "lenhart": dict(
        osim="lenhart2015/lenhart2015.osim",
        trc="lenhart2015/motion/overground_17.trc",
        grf="lenhart2015/motion/overground_17_grf.mot",
        external_loads="lenhart2015/motion/overground_17_ext_loads.xml",
        reserves="lenhart2015/lenhart2015_reserve_actuators.xml",
    ),
}

# Settings (all recorded in the JSON summary).
IK_ACCURACY = 1e-8  # OpenSim's usual 1e-5 stops short of the optimum (arm coordinates off by up to 12 deg)
IK_CONSTRAINT_WEIGHT = float("inf")
LOWPASS_HZ = 6.0
SO_ACTIVATION_EXPONENT = 2.0
SO_USE_MUSCLE_PHYSIOLOGY = True
# OpenSim's GUI defaults are convergence 1e-4 and 100 iterations. At 1e-4 Ipopt stops short of
# the optimum (activations of muscles in no equation end at 0.0104-0.0155 instead of the 0.01
# floor; small muscles differ by up to 5 % of their peak from the converged solution); with
# the reserve files as given it cannot go tighter (at 1e-5 'Restoration failed' in 39 of 41
# Lenhart stance frames), because reserves of optimal force 1 that carry hundreds of newtons
# (pelvis_ty) make the problem badly scaled. Rescaling the reserves of coordinates no muscle
# spans (their forces are fixed by equilibrium alone, see scale_unspanned_reserves) lets
# Ipopt converge to 1e-6 at every frame.
SO_CONVERGENCE = 1e-6
SO_MAX_ITERATIONS = 1000
SO_UNSPANNED_RESERVE_OPTIMAL_FORCE = 1000.0
N_POSES = 201
N_SCREEN_POSES = 9
SO_VIOLATION_FLAG = 1e-4  # constraint violations above this are listed in the summary
GRF_CONTACT_N = 20.0  # vertical force threshold for the contact intervals in the summary
MOMENT_ARM_ZERO_TOL = 1e-7  # m (or m/m for translational coordinates)


# ----------------------------------------------------------------------------- helpers
def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def joint_coordinates(model_el: ET.Element) -> dict[str, list[str]]:
    out = {}
    for js in model_el.iter("JointSet"):
        for obj in js.find("objects"):
            out[obj.get("name")] = [c.get("name") for c in obj.iter("Coordinate")]
    return out


def coordinates_to_lock(model_el: ET.Element) -> list[str]:
    jc = joint_coordinates(model_el)
    lock = [c for c in KNEE_SECONDARY_R if c in jc.get("knee_r", [])]
    lock += jc.get("pf_r", [])
    lock += [c for c in jc.get("knee_l", []) if c != "knee_flex_l"]
    lock += jc.get("pf_l", [])
    return lock


def edit_model(src: Path, dst: Path, drop: tuple[str, ...], lock: list[str]) -> dict:
    """Copy an .osim file, removing elements of the types in `drop` and locking `lock`."""
    tree = ET.parse(src)
    model_el = tree.getroot().find("Model")
    removed: dict[str, list[str]] = {}
    for parent in model_el.iter():
        if parent.tag != "objects":
            continue
        for child in list(parent):
            if child.tag in drop:
                parent.remove(child)
                removed.setdefault(child.tag, []).append(child.get("name"))
    locked = []
    for coord in model_el.iter("Coordinate"):
        if coord.get("name") in lock:
            el = coord.find("locked")
            if el is None:
                el = ET.SubElement(coord, "locked")
            el.text = "true"
            locked.append(coord.get("name"))
    missing = sorted(set(lock) - set(locked))
    if missing:
        raise RuntimeError(f"{src}: coordinates to lock not found: {missing}")
    tree.write(dst, encoding="UTF-8", xml_declaration=True)
    return {"removed": {k: len(v) for k, v in removed.items()},
            "removed_names": removed, "locked": locked}


def _float(tok: str) -> float:
    tok = tok.strip()
    if not tok:
        return np.nan
    try:
        return float(tok)
    except ValueError:  # e.g. "-nan(ind)" written by some exporters
        return np.nan


def read_trc(path: Path):
    """Read a TRC file robustly (blank, 'nan' and '-nan(ind)' entries become NaN)."""
    lines = path.read_text().splitlines()
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    meta = {k.strip(): v.strip() for k, v in zip(keys, vals)}
    names = [n.strip() for n in lines[3].split("\t")[2:] if n.strip()]
    ncol = 2 + 3 * len(names)
    rows = []
    for line in lines[5:]:
        if not line.strip():
            continue
        tok = line.split("\t")
        row = [_float(t) for t in tok[:ncol]]
        row += [np.nan] * (ncol - len(row))
        rows.append(row)
    arr = np.array(rows)
    return meta, names, arr[:, 1], arr[:, 2:].reshape(len(arr), len(names), 3)


def write_trc(path: Path, names, time_s, xyz_mm, rate):
    """Write marker data with OpenSim's own TRC writer (NaN = missing)."""
    table = osim.TimeSeriesTableVec3()
    table.setColumnLabels(list(names))
    for i, t in enumerate(time_s):
        row = osim.RowVectorVec3(len(names))
        for j in range(len(names)):
            x, y, z = xyz_mm[i, j]
            row[j] = osim.Vec3(float(x), float(y), float(z))
        table.appendRow(float(t), row)
    table.addTableMetaDataString("DataRate", str(rate))
    table.addTableMetaDataString("CameraRate", str(rate))
    table.addTableMetaDataString("Units", "mm")
    osim.TRCFileAdapter.write(table, str(path))


def storage_to_arrays(sto: "osim.Storage"):
    labels = [sto.getColumnLabels().get(i) for i in range(sto.getColumnLabels().getSize())]
    n = sto.getSize()
    times = np.array([sto.getStateVector(i).getTime() for i in range(n)])
    data = np.empty((n, len(labels) - 1))
    for i in range(n):
        d = sto.getStateVector(i).getData()
        data[i] = [d.get(j) for j in range(d.getSize())]
    return times, labels[1:], data


def read_sto(path: Path, model=None):
    sto = osim.Storage(str(path))
    if model is not None and sto.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(sto)
    return storage_to_arrays(sto)


def select_columns(labels, data, wanted):
    idx = {l: i for i, l in enumerate(labels)}
    return np.column_stack([data[:, idx[w]] for w in wanted])


def parse_log(path: Path):
    """Timestamps and messages of OpenSim's log file sink."""
    pat = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d+)\] \[(\w+)\] (.*)$")
    out = []
    if not path.exists():
        return out
    for line in path.read_text(errors="replace").splitlines():
        m = pat.match(line)
        if m:
            ts = time.mktime(time.strptime(m.group(1).split(".")[0], "%Y-%m-%d %H:%M:%S"))
            ts += float("0." + m.group(1).split(".")[1])
            out.append((ts, m.group(2), m.group(3)))
        elif out:
            out[-1] = (out[-1][0], out[-1][1], out[-1][2] + "\n" + line)
    return out


class Log:
    """Route OpenSim's log to one file per step (timestamps to the millisecond)."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.current = None

    def start(self, step: str) -> Path:
        self.stop()
        osim.Logger.removeFileSink()  # also the default opensim.log sink, if any
        self.current = self.workdir / f"opensim_{step}.log"
        if self.current.exists():
            self.current.unlink()
        osim.Logger.addFileSink(str(self.current))
        return self.current

    def stop(self):
        if self.current is not None:
            osim.Logger.removeFileSink()
            self.current = None


def count_missing_mesh_warnings(path: Path) -> int:
    return sum(1 for _, lvl, msg in parse_log(path)
               if lvl == "warning" and msg.startswith("Couldn't find file"))


# ----------------------------------------------------------------------------- steps
def default_pose(model_path: Path):
    model = osim.Model(str(model_path))
    state = model.initSystem()
    model.realizePosition(state)
    cs = model.getCoordinateSet()
    names = [cs.get(i).getName() for i in range(cs.getSize())]
    q0 = np.array([cs.get(i).getDefaultValue() for i in range(cs.getSize())])
    q_state = np.array([cs.get(i).getValue(state) for i in range(cs.getSize())])

    def t44(frame):
        tr = frame.getTransformInGround(state)
        r, p = tr.R(), tr.p()
        m = np.eye(4)
        for i in range(3):
            for j in range(3):
                m[i, j] = r.get(i, j)
            m[i, 3] = p.get(i)
        return m

    bs = model.getBodySet()
    body_names = [bs.get(i).getName() for i in range(bs.getSize())]
    body_T = np.array([t44(bs.get(i)) for i in range(bs.getSize())])
    frame_names, frame_T = [], []
    for fr in model.getComponentsList():
        if fr.getConcreteClassName() == "PhysicalOffsetFrame":
            f = osim.PhysicalOffsetFrame.safeDownCast(fr)
            frame_names.append(f.getAbsolutePathString())
            frame_T.append(t44(f))
    return dict(coordinate_names=names, q0=q0, q_state=q_state, body_names=body_names,
                body_T=body_T, frame_names=frame_names, frame_T=np.array(frame_T))


def run_ik(model_path: Path, trc_path: Path, markers, workdir: Path, t0: float, t1: float, accuracy: float = None):
    model = osim.Model(str(model_path))
    model.initSystem()
    ik = osim.InverseKinematicsTool()
    ik.setName("ik")
    ik.setModel(model)
    ik.setMarkerDataFileName(str(trc_path))
    ik.setStartTime(t0)
    ik.setEndTime(t1)
    ik.set_accuracy(IK_ACCURACY if accuracy is None else accuracy)
    ik.set_constraint_weight(IK_CONSTRAINT_WEIGHT)
    ik.set_report_errors(True)
    ik.set_report_marker_locations(True)
    ik.setResultsDir(str(workdir))
    ik.setOutputMotionFileName(str(workdir / "ik.mot"))
    tasks = ik.getIKTaskSet()
    for name in markers:
        task = osim.IKMarkerTask()
        task.setName(name)
        task.setApply(True)
        task.setWeight(1.0)
        tasks.cloneAndAppend(task)
    ik.printToXML(str(workdir / "ik_setup.xml"))
    tic = time.perf_counter()
    ik.run()
    wall = time.perf_counter() - tic
    return wall


def run_id(model_path: Path, ik_mot: Path, ext_loads: Path, workdir: Path, t0, t1):
    idt = osim.InverseDynamicsTool()
    idt.setName("id")
    idt.setModelFileName(str(model_path))
    idt.setCoordinatesFileName(str(ik_mot))
    idt.setExternalLoadsFileName(str(ext_loads))
    idt.setLowpassCutoffFrequency(LOWPASS_HZ)
    idt.setStartTime(t0)
    idt.setEndTime(t1)
    excl = osim.ArrayStr()
    excl.append("All")  # pure inverse dynamics: inertia, gravity, external loads only
    idt.setExcludedForces(excl)
    idt.setResultsDir(str(workdir))
    idt.setOutputGenForceFileName("id.sto")
    setup = workdir / "id_setup.xml"
    idt.printToXML(str(setup))
    tool = osim.InverseDynamicsTool(str(setup))
    tic = time.perf_counter()
    tool.run()
    return time.perf_counter() - tic


def filtered_coordinates(ik_mot: Path, model):
    """The coordinates exactly as ID/AnalyzeTool filter them (pad n/2, lowpassIIR)."""
    sto = osim.Storage(str(ik_mot))
    sto.pad(sto.getSize() // 2)
    sto.lowpassIIR(LOWPASS_HZ)
    if sto.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(sto)
    return storage_to_arrays(sto)


def muscle_topology_coordinates(model, muscle) -> set[str]:
    """Coordinates of the joints between the bodies that carry the muscle's path points."""
    js = model.getJointSet()
    parent_of = {}
    for i in range(js.getSize()):
        j = js.get(i)
        child = j.getChildFrame().findBaseFrame().getName()
        parent = j.getParentFrame().findBaseFrame().getName()
        parent_of[child] = (parent, [j.get_coordinates(k).getName()
                                     for k in range(j.numCoordinates())])

    def chain(body):
        out = []
        while body in parent_of:
            parent, coords = parent_of[body]
            out.append((body, coords))
            body = parent
        return out

    pps = muscle.getGeometryPath().getPathPointSet()
    bodies = {pps.get(i).getParentFrame().findBaseFrame().getName() for i in range(pps.getSize())}
    coords: set[str] = set()
    chains = [dict(chain(b)) for b in bodies]
    for a in chains:
        for b in chains:
            for body in set(a) ^ set(b):
                coords.update(a[body] if body in a else b[body])
    return coords


def muscle_geometry(model_path: Path, times, q, coord_names, locked):
    """Lengths and moment arms at N_POSES poses spread evenly over the IK trajectory."""
    model = osim.Model(str(model_path))
    state = model.initSystem()
    cs = model.getCoordinateSet()
    mus = model.getMuscles()
    muscle_names = [mus.get(i).getName() for i in range(mus.getSize())]
    free = [c for c in coord_names if c not in locked]
    col = {c: i for i, c in enumerate(coord_names)}
    idx = np.unique(np.round(np.linspace(0, len(times) - 1, N_POSES)).astype(int))
    poses = q[idx]

    def set_pose(qrow):
        for c in free:
            cs.get(c).setValue(state, float(qrow[col[c]]), False)
        model.realizePosition(state)

    tic = time.perf_counter()
    # Screening: every muscle x every unlocked coordinate at a few poses.
    screen_idx = np.unique(np.round(np.linspace(0, len(idx) - 1, N_SCREEN_POSES)).astype(int))
    screen = np.zeros((len(muscle_names), len(free)), bool)
    for p in screen_idx:
        set_pose(poses[p])
        for m in range(len(muscle_names)):
            path = mus.get(m).getGeometryPath()
            for k, c in enumerate(free):
                if abs(path.computeMomentArm(state, cs.get(c))) > MOMENT_ARM_ZERO_TOL:
                    screen[m, k] = True
    topo = np.zeros_like(screen)
    for m in range(len(muscle_names)):
        tc = muscle_topology_coordinates(model, mus.get(m))
        for k, c in enumerate(free):
            topo[m, k] = c in tc
    computed = screen | topo
    # Record the quadriceps about knee_flex_r even if (as expected) it is zero.
    if "knee_flex_r" in free:
        for name in QUADRICEPS:
            if name in muscle_names:
                computed[muscle_names.index(name), free.index("knee_flex_r")] = True
    t_screen = time.perf_counter() - tic

    tic = time.perf_counter()
    lengths = np.empty((len(idx), len(muscle_names)))
    arms = np.zeros((len(idx), len(muscle_names), len(free)))
    pairs = np.argwhere(computed)
    for p in range(len(idx)):
        set_pose(poses[p])
        for m in range(len(muscle_names)):
            lengths[p, m] = mus.get(m).getLength(state)
        for m, k in pairs:
            arms[p, m, k] = mus.get(int(m)).getGeometryPath().computeMomentArm(
                state, cs.get(free[k]))
    t_full = time.perf_counter() - tic
    mask = computed & (np.abs(arms) > MOMENT_ARM_ZERO_TOL).any(axis=0)
    return dict(
        muscle_names=muscle_names, ma_coordinate_names=free, pose_index=idx,
        pose_time=times[idx], poses=poses, lengths=lengths, arms=arms, mask=mask,
        computed=computed, screen=screen, topology=topo,
        t_screen=t_screen, t_full=t_full, n_moment_arm_calls=int(len(pairs) * len(idx)),
    )


def scale_unspanned_reserves(src: Path, dst: Path, spanned: set[str], optimal_force: float) -> dict:
    """Copy a reserve ForceSet file, setting ``optimal_force`` of every CoordinateActuator whose
    coordinate no muscle spans (not in ``spanned``) to ``optimal_force``.

    Such a reserve is alone in its equilibrium equation, so its generalised force is fixed
    (= the ID force) whatever its optimal force, and the muscles' solution is unchanged; only
    the problem's scaling changes (pelvis_ty's reserve of optimal force 1 carries the body weight
    when no foot is on a plate, a control of ~800 in a problem whose muscle controls are <= 1)."""
    tree = ET.parse(src)
    changed = {}
    for ca in tree.getroot().iter("CoordinateActuator"):
        coord = (ca.findtext("coordinate") or "").strip()
        if not coord or coord in spanned:
            continue
        el = ca.find("optimal_force")
        if el is None:
            el = ET.SubElement(ca, "optimal_force")
        old_val = float(el.text) if el.text and el.text.strip() else 1.0
        el.text = repr(float(optimal_force))
        changed[ca.get("name")] = {"coordinate": coord, "from": old_val, "to": float(optimal_force)}
    tree.write(dst, encoding="UTF-8", xml_declaration=True)
    return changed


def run_so(model_path: Path, reserves: Path, ik_mot: Path, ext_loads: Path, workdir: Path,
           t0: float, t1: float, convergence: float = SO_CONVERGENCE,
           max_iterations: int = SO_MAX_ITERATIONS):
    at = osim.AnalyzeTool()
    at.setName("so")
    at.setModelFilename(str(model_path))
    at.setReplaceForceSet(False)
    fsf = osim.ArrayStr()
    fsf.append(str(reserves))
    at.setForceSetFiles(fsf)
    at.setResultsDir(str(workdir))
    at.setInitialTime(t0)
    at.setFinalTime(t1)
    at.setCoordinatesFileName(str(ik_mot))
    at.setLowpassCutoffFrequency(LOWPASS_HZ)
    at.setExternalLoadsFileName(str(ext_loads))
    at.setSolveForEquilibrium(False)
    so = osim.StaticOptimization()
    so.setName("StaticOptimization")
    so.setStartTime(t0)
    so.setEndTime(t1)
    so.setStepInterval(1)
    so.setInDegrees(False)
    so.setUseModelForceSet(True)
    so.setActivationExponent(SO_ACTIVATION_EXPONENT)
    so.setUseMusclePhysiology(SO_USE_MUSCLE_PHYSIOLOGY)
    so.setConvergenceCriterion(convergence)
    so.setMaxIterations(max_iterations)
    at.getAnalysisSet().cloneAndAppend(so)
    setup = workdir / "so_setup.xml"
    at.printToXML(str(setup))
    tool = osim.AnalyzeTool(str(setup))
    tic = time.perf_counter()
    tool.run()
    return time.perf_counter() - tic


def so_frame_log(entries):
    """Per-frame performance, constraint violation, failures and timestamps from the log."""
    perf = re.compile(r"time\s*=\s*([-+0-9.eE]+)\s+Performance\s*=\s*([-+0-9.eEnaif]+)"
                      r"\s+Constraint violation\s*=\s*([-+0-9.eEnaif]+)")
    fail = re.compile(r"could not find a solution at time\s*=\s*"
                      r"([-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)")
    why = re.compile(r"Optimizer failed: (.*)")
    frames, failed, stamps, messages, reasons = [], [], [], [], {}
    last_reason = None
    for ts, lvl, msg in entries:
        w = why.search(msg)
        if w:
            last_reason = w.group(1).strip()
        m = perf.search(msg)
        if m:
            frames.append((float(m.group(1)), float(m.group(2)), float(m.group(3))))
            stamps.append(ts)
        f = fail.search(msg)
        if f:
            failed.append(float(f.group(1)))
            key = last_reason or "unknown"
            reasons[key] = reasons.get(key, 0) + 1
            last_reason = None
        if (lvl in ("warning", "error", "critical") and not msg.startswith("Couldn't find file")
                and not msg.startswith("Coordinate.setValue:")):
            messages.append(msg.strip()[:300])
    return frames, failed, stamps, messages, reasons


# ----------------------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", choices=sorted(MODELS), required=True)
    ap.add_argument("--out", type=Path, required=True, help="output .npz (JSON written next to it)")
    ap.add_argument("--so-start", type=float, default=None,
                    help="start time of static optimisation (default: start of ID range)")
    ap.add_argument("--so-end", type=float, default=None,
                    help="end time of static optimisation (default: end of ID range)")
    ap.add_argument("--skip-so", action="store_true", help="skip static optimisation")
    ap.add_argument("--ik-accuracy", type=float, default=IK_ACCURACY,
                    help=f"InverseKinematicsTool accuracy (default {IK_ACCURACY:g}, OpenSim's usual setting)")
    ap.add_argument("--so-convergence", type=float, default=SO_CONVERGENCE,
                    help=f"StaticOptimization convergence criterion (default {SO_CONVERGENCE:g})")
    ap.add_argument("--so-unspanned-reserve-optimal-force", type=float,
                    default=SO_UNSPANNED_RESERVE_OPTIMAL_FORCE,
                    help="optimal force given to the reserves of coordinates that no muscle spans "
                         f"(default {SO_UNSPANNED_RESERVE_OPTIMAL_FORCE:g}; 0 keeps the reserve "
                         "file's values); rescales OpenSim's optimisation problem, not its muscle "
                         "solution")
    ap.add_argument("--so-max-iterations", type=int, default=SO_MAX_ITERATIONS,
                    help=f"StaticOptimization max iterations (default {SO_MAX_ITERATIONS})")
    args = ap.parse_args(argv)

    cfg = {k: DATA / v for k, v in MODELS[args.model].items()}
    for k, p in cfg.items():
        if not p.exists():
            sys.exit(f"missing input {k}: {p} (the shared data set lives in ../shared/data)")
    out = args.out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    json_path = out.with_suffix(".json")
    workdir = out.parent / (out.stem + "_files")
    workdir.mkdir(exist_ok=True)
    os.chdir(workdir)  # OpenSim writes opensim.log and relative files into the cwd
    log = Log(workdir)
    osim.Logger.setLevelString("info")
    t_start = time.perf_counter()
    summary: dict = {
        "what": "OpenSim 4.6 reference results (IK, ID, muscle-tendon lengths and moment "
                "arms, static optimisation, timings) for the project's musculoskeletal "
                "benchmarks; computed with stock OpenSim, not by the project",
        "model_key": args.model,
        "opensim_version": osim.GetVersionAndDate(),
        "python": sys.version.split()[0],
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "processor": platform.processor()},
        "script": {"path": str(Path(__file__).resolve()), "sha256": sha256(Path(__file__))},
        "inputs": {k: {"path": str(p), "sha256": sha256(p)} for k, p in cfg.items()},
        "outputs": {"npz": str(out), "json": str(json_path), "opensim_files": str(workdir)},
        "units": "SI: m, rad, s, N, N m; moment arms in m (rotational) or m/m (translational), "
                 "OpenSim sign convention r = -dL/dq",
        "failures": [],
    }
    arrays: dict[str, np.ndarray] = {}
    load = {"start": os.getloadavg()[0]}

    # ---- model copies
    src_tree = ET.parse(cfg["osim"]).getroot().find("Model")
    lock = coordinates_to_lock(src_tree)
    model_ik = workdir / f"{args.model}_nojam_locked.osim"
    model_so = workdir / f"{args.model}_nojam_noligaments_locked.osim"
    lp = log.start("load")
    ed_ik = edit_model(cfg["osim"], model_ik, JAM_ELEMENTS, lock)
    ed_so = edit_model(cfg["osim"], model_so, JAM_ELEMENTS + (LIGAMENT_ELEMENT,), lock)
    nojam_free = workdir / f"{args.model}_nojam.osim"
    edit_model(cfg["osim"], nojam_free, JAM_ELEMENTS, [])  # unlocked copy, for reference
    tic = time.perf_counter()
    probe = osim.Model(str(model_ik))
    probe.initSystem()
    t_load = time.perf_counter() - tic
    fs = probe.getForceSet()
    force_types: dict[str, int] = {}
    for i in range(fs.getSize()):
        cls = fs.get(i).getConcreteClassName()
        force_types[cls] = force_types.get(cls, 0) + 1
    log.stop()
    summary["model_edits"] = {
        "all_copies": f"removed OpenSim-JAM elements {list(JAM_ELEMENTS)}: "
                      f"{ed_ik['removed_names']}",
        "locked_coordinates_at_default": ed_ik["locked"],
        "locking_reason": "knee secondary (knee_add/rot/tx/ty/tz_r), all pf_r coordinates and "
                          "the left-side equivalents are LOCKED at their default values in "
                          "every step: inverse kinematics cannot resolve them from skin markers",
        "ik_and_muscle_geometry_model": model_ik.name,
        "id_and_so_model": model_so.name,
        "id_and_so_model_also_removed": {LIGAMENT_ELEMENT: ed_so["removed"].get(LIGAMENT_ELEMENT, 0)},
        "ligament_removal_reason": "with the ligaments, OpenSim SO on DM gave ~12 kN patellar "
                                   "tendon force and failed at about half the frames (issue)",
        "geometry": "mesh files are not needed for computation and are not searched for; "
                    f"OpenSim warned about {count_missing_mesh_warnings(lp)} missing geometry "
                    "files while loading (ignored)",
        "stock_opensim_loads_model_after_jam_removal": True,
        "model_load_and_initSystem_s": t_load,
        "force_types_after_jam_removal": force_types,
    }
    arrays["locked_coordinate_names"] = np.array(ed_ik["locked"])

    # ---- a. default pose
    lp = log.start("default_pose")
    dp = default_pose(model_ik)
    log.stop()
    arrays.update(
        coordinate_names=np.array(dp["coordinate_names"]),
        default_q=dp["q0"],
        body_names=np.array(dp["body_names"]),
        default_body_T_ground=dp["body_T"],
        frame_names=np.array(dp["frame_names"]),
        default_frame_T_ground=dp["frame_T"],
    )
    summary["default_pose"] = {
        "n_coordinates": len(dp["coordinate_names"]), "n_bodies": len(dp["body_names"]),
        "n_offset_frames": len(dp["frame_names"]),
        "state_equals_default_values": bool(np.allclose(dp["q0"], dp["q_state"])),
        "keys": ["coordinate_names", "default_q", "body_names", "default_body_T_ground",
                 "frame_names", "default_frame_T_ground"],
    }
    ref = cfg["osim"].parent / "default_pose.json"
    if ref.exists():
        frames = json.loads(ref.read_text()).get("frames", {})
        lookup = dict(zip(dp["body_names"], dp["body_T"]))
        lookup.update({f"/bodyset/{n}": T for n, T in zip(dp["body_names"], dp["body_T"])})
        lookup.update(dict(zip(dp["frame_names"], dp["frame_T"])))
        diffs = {k: float(np.abs(np.array(v) - lookup[k]).max())
                 for k, v in frames.items() if k in lookup}
        summary["default_pose"]["max_abs_diff_vs_default_pose_json"] = diffs

    # ---- inputs: markers and external loads
    meta, trc_names, trc_t, trc_xyz = read_trc(cfg["trc"])
    rate = float(meta.get("DataRate", "nan"))
    units = meta.get("Units", "mm")
    scale = {"mm": 1.0, "m": 1000.0}[units]
    trc_xyz = trc_xyz * scale  # mm from here on
    model_markers = [probe.getMarkerSet().get(i).getName()
                     for i in range(probe.getMarkerSet().getSize())]
    in_both = [n for n in trc_names if n in model_markers]
    sel = [trc_names.index(n) for n in in_both]
    xyz = trc_xyz[:, sel].copy()
    zero = np.all(xyz == 0.0, axis=2)
    xyz[zero] = np.nan  # an exact (0, 0, 0) is how this exporter marks a missing marker
    absent = np.all(np.isnan(xyz).any(axis=2), axis=0)
    used = [n for n, a in zip(in_both, absent) if not a]
    excluded = [n for n, a in zip(in_both, absent) if a]
    keep = [i for i, a in enumerate(absent) if not a]
    xyz = xyz[:, keep]
    # Time column: DM's is rounded to the millisecond (steps alternate 8 and 9 ms at 120 Hz).
    # OpenSim's low-pass (ID, AnalyzeTool) resamples non-uniform data at the SMALLEST step,
    # which would put ID/SO on a 125 Hz grid unlike IK; so the copy gets the nominal grid
    # t0 + i/DataRate when that moves no sample by more than 1 ms.
    nominal = trc_t[0] + np.arange(len(trc_t)) / rate
    time_shift = float(np.abs(nominal - trc_t).max())
    time_regularised = bool(np.ptp(np.diff(trc_t)) > 1e-9 and time_shift <= 1e-3)
    if time_regularised:
        trc_t = nominal
    trc_clean = workdir / "markers_clean.trc"
    write_trc(trc_clean, used, trc_t, xyz, rate)
    gaps = {n: int(np.isnan(xyz[:, j]).any(axis=1).sum()) for j, n in enumerate(used)
            if np.isnan(xyz[:, j]).any()}

    el_tree = ET.parse(cfg["external_loads"])
    df_el = el_tree.getroot().find(".//datafile")
    original_datafile = (df_el.text or "").strip()
    df_el.text = str(cfg["grf"])
    for kin in el_tree.getroot().iter("external_loads_model_kinematics_file"):
        kin.text = ""
    ext_loads = workdir / "external_loads.xml"
    el_tree.write(ext_loads, encoding="UTF-8", xml_declaration=True)
    grf_t, grf_labels, grf_data = read_sto(cfg["grf"])
    contact = {}
    for ef in el_tree.getroot().iter("ExternalForce"):
        col = (ef.findtext("force_identifier") or "").strip() + "y"
        if col in grf_labels:
            on = grf_data[:, grf_labels.index(col)] > GRF_CONTACT_N
            edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
            contact[f"{ef.get('name')} ({(ef.findtext('applied_to_body') or '').strip()})"] = [
                [float(grf_t[a]), float(grf_t[b - 1])] for a, b in zip(edges[::2], edges[1::2])]
    summary["external_loads"] = {
        "file": str(cfg["external_loads"]), "grf": str(cfg["grf"]),
        "datafile_in_original_xml": original_datafile,
        "datafile_used": cfg["grf"].name,
        "datafile_changed": original_datafile != cfg["grf"].name,
        "grf_time_range": [float(grf_t[0]), float(grf_t[-1])],
        f"contact_intervals_vertical_force_above_{GRF_CONTACT_N:g}N": contact,
        "contact_note": "ID and SO run over every frame with GRF data; frames without foot "
                        "contact on a plate (e.g. overground steps off the plates) carry the "
                        "body weight in the pelvis residual/reserves",
    }

    # ---- b. inverse kinematics
    weights = {n: 1.0 for n in used}
    t0, t1 = float(trc_t[0]), float(trc_t[-1])
    load["ik"] = os.getloadavg()[0]
    lp = log.start("ik")
    try:
        t_ik = run_ik(model_ik, trc_clean, used, workdir, t0, t1, accuracy=args.ik_accuracy)
    finally:
        log.stop()
    ik_t, ik_labels, ik_data = read_sto(workdir / "ik.mot", probe)
    cn = dp["coordinate_names"]
    ik_q = select_columns(ik_labels, ik_data, cn)
    err_t, err_labels, err_data = read_sto(workdir / "ik_ik_marker_errors.sto")
    loc_t, loc_labels, loc_data = read_sto(workdir / "ik_ik_model_marker_locations.sto")
    model_loc = np.stack([select_columns(loc_labels, loc_data, [f"{n}_t{a}" for a in "xyz"])
                          for n in used], axis=1)  # frames x markers x 3, model units (m)
    fi = np.clip(np.searchsorted(trc_t, ik_t), 1, len(trc_t) - 1)
    fi = np.where(np.abs(trc_t[fi - 1] - ik_t) <= np.abs(trc_t[fi] - ik_t), fi - 1, fi)
    if np.abs(trc_t[fi] - ik_t).max() > 0.25 / rate:
        raise RuntimeError("IK output times do not match the marker frames")
    exp_loc = xyz[fi] / 1000.0
    marker_err = np.linalg.norm(model_loc - exp_loc, axis=2)  # NaN where the marker is missing
    arrays.update(
        ik_time=ik_t, ik_q=ik_q, ik_coordinate_names=np.array(cn),
        ik_marker_names=np.array(used), ik_marker_weights=np.array([weights[n] for n in used]),
        ik_marker_error=marker_err,
        ik_marker_error_rms=select_columns(err_labels, err_data, ["marker_error_RMS"])[:, 0],
        ik_marker_error_max=select_columns(err_labels, err_data, ["marker_error_max"])[:, 0],
        ik_total_squared_error=select_columns(err_labels, err_data, ["total_squared_error"])[:, 0],
        ik_markers_experimental=exp_loc, ik_markers_model=model_loc,
    )
    locked_ok = float(np.abs(ik_q[:, [cn.index(c) for c in lock]]
                             - dp["q0"][[cn.index(c) for c in lock]]).max())
    summary["ik"] = {
        "tool": "InverseKinematicsTool", "trial": cfg["trc"].name,
        "time_range": [t0, t1], "n_frames": int(len(ik_t)), "marker_rate_hz": rate,
        "accuracy": args.ik_accuracy, "constraint_weight": "inf",
        "marker_weights": weights,
        "marker_weight_convention": "none found in the data set; weight 1 for every marker",
        "markers_in_model_and_trc": len(in_both),
        "markers_excluded_absent_in_every_frame": excluded,
        "markers_excluded_reason": "these columns are (0, 0, 0) in every frame of the TRC "
                                   "(the exporter's code for a missing marker)",
        "marker_frames_missing": gaps,
        "missing_marker_handling": "exact (0,0,0) entries and non-numeric entries ('-nan(ind)') "
                                   "set to NaN in a cleaned copy of the TRC, which OpenSim skips",
        "trc_markers_not_in_model": [n for n in trc_names if n not in model_markers],
        "trc_time_regularised": time_regularised,
        "trc_time_regularised_note": "time column replaced by t0 + i/DataRate in the cleaned "
                                     "copy (the file's times are rounded to 1 ms); largest "
                                     f"change {time_shift * 1e3:.3f} ms" if time_regularised
                                     else "time column used as is",
        "locked_coordinates": lock,
        "locked_coordinates_note": "LOCKED at their defaults (not solved by IK); max deviation "
                                   f"from default in the IK output {locked_ok:.3g}",
        "marker_error_rms_m": {"mean": float(np.nanmean(arrays["ik_marker_error_rms"])),
                               "max": float(np.nanmax(arrays["ik_marker_error_rms"]))},
        "marker_error_max_m": {"mean": float(np.nanmean(arrays["ik_marker_error_max"])),
                               "max": float(np.nanmax(arrays["ik_marker_error_max"]))},
        "per_marker_rms_error_m": {n: float(np.sqrt(np.nanmean(marker_err[:, j] ** 2)))
                                   for j, n in enumerate(used)},
        "wall_time_s": t_ik, "per_frame_ms": 1e3 * t_ik / len(ik_t),
        "keys": ["ik_time", "ik_q", "ik_coordinate_names", "ik_marker_names",
                 "ik_marker_weights", "ik_marker_error (frames x markers, m; NaN = missing)",
                 "ik_marker_error_rms", "ik_marker_error_max", "ik_total_squared_error",
                 "ik_markers_experimental", "ik_markers_model"],
    }

    # ---- c. inverse dynamics
    # ID/SO over the IK frames that lie inside the GRF data (no extrapolated loads).
    inside = ik_t[(ik_t >= grf_t[0] - 1e-9) & (ik_t <= grf_t[-1] + 1e-9)]
    id_t0, id_t1 = float(inside[0]), float(inside[-1])
    load["id"] = os.getloadavg()[0]
    lp = log.start("id")
    try:
        t_id = run_id(model_so, workdir / "ik.mot", ext_loads, workdir, id_t0, id_t1)
    finally:
        log.stop()
    id_time, id_labels, id_data = read_sto(workdir / "id.sto")
    id_offset = float(np.abs(id_time[:, None] - ik_t[None, :]).min(axis=1).max())
    id_coord = []
    for lab in id_labels:
        c = re.sub(r"_(moment|force)$", "", lab)
        id_coord.append(c)
    f_t, f_labels, f_data = filtered_coordinates(workdir / "ik.mot", probe)
    keep_rows = [int(np.argmin(np.abs(f_t - t))) for t in id_time]
    arrays.update(
        id_time=id_time, id_tau=id_data, id_labels=np.array(id_labels),
        id_coordinate_names=np.array(id_coord),
        id_q_filtered=select_columns(f_labels, f_data, cn)[keep_rows],
    )
    summary["id"] = {
        "tool": "InverseDynamicsTool", "time_range": [id_t0, id_t1],
        "time_range_note": "the IK frames inside the GRF data's time range",
        "same_frames_as_ik": bool(len(id_time) == len(inside) and id_offset < 0.01 / rate),
        "max_time_offset_vs_ik_frames_s": id_offset,
        "time_offset_note": "ik.mot stores times to 1e-8 s, so OpenSim's low-pass sees a "
                            "not quite uniform grid and resamples it; the ID/SO frames are the "
                            "IK frames to within max_time_offset_vs_ik_frames_s",
        "n_frames": int(len(id_time)),
        "coordinates_file": "ik.mot (this script's IK result)",
        "lowpass_cutoff_frequency_for_coordinates_hz": LOWPASS_HZ,
        "filter": "OpenSim's built-in: Storage.pad(n/2) then Storage.lowpassIIR(6 Hz), then "
                  "GCV quintic splines for velocities and accelerations; the filtered "
                  "coordinates are stored as id_q_filtered (same OpenSim calls)",
        "forces_to_exclude": ["All"],
        "forces_note": "all model forces disabled (muscles, passive springs); the generalized "
                       "forces are from inertia, gravity and the external loads only. Locked "
                       "coordinates are reported too (the force needed to hold them)",
        "external_loads": ext_loads.name,
        "wall_time_s": t_id, "per_frame_ms": 1e3 * t_id / max(1, len(id_time)),
        "keys": ["id_time", "id_tau (frames x id_labels; N m or N)", "id_labels",
                 "id_coordinate_names", "id_q_filtered (frames x coordinate_names)"],
    }

    # ---- d. muscle-tendon lengths and moment arms
    load["muscle_geometry"] = os.getloadavg()[0]
    lp = log.start("muscle_geometry")
    try:
        mg = muscle_geometry(model_ik, ik_t, ik_q, cn, set(lock))
    finally:
        log.stop()
    free = mg["ma_coordinate_names"]
    arrays.update(
        muscle_names=np.array(mg["muscle_names"]),
        mtl_pose_index=mg["pose_index"], mtl_pose_time=mg["pose_time"], mtl_poses=mg["poses"],
        mtl_pose_coordinate_names=np.array(cn),
        mtl_lengths=mg["lengths"],
        moment_arm_coordinate_names=np.array(free),
        moment_arms=mg["arms"], moment_arm_mask=mg["mask"],
        moment_arm_computed=mg["computed"],
    )
    quad = {}
    if "knee_flex_r" in free:
        k = free.index("knee_flex_r")
        for name in QUADRICEPS:
            if name in mg["muscle_names"]:
                r = mg["arms"][:, mg["muscle_names"].index(name), k]
                quad[name] = {"min": float(r.min()), "max": float(r.max()),
                              "max_abs": float(np.abs(r).max())}
    pairs = {m: [free[k] for k in np.flatnonzero(mg["mask"][i])]
             for i, m in enumerate(mg["muscle_names"])}
    summary["muscle_geometry"] = {
        "n_poses": int(len(mg["pose_index"])),
        "pose_sampling": f"{len(mg['pose_index'])} IK frames evenly spaced over the whole IK "
                         "trajectory (unfiltered IK coordinates; indices in mtl_pose_index)",
        "length": "Muscle.getLength (muscle-tendon path length, m)",
        "moment_arm": "GeometryPath.computeMomentArm (OpenSim MomentArmSolver), for unlocked "
                      "coordinates only",
        "pair_selection": f"every muscle x unlocked coordinate screened at {N_SCREEN_POSES} "
                          "of the poses, plus coordinates of the joints between the path-point "
                          "bodies, plus the quadriceps about knee_flex_r; moment_arm_mask = "
                          f"|r| > {MOMENT_ARM_ZERO_TOL} at some pose",
        "n_pairs_nonzero": int(mg["mask"].sum()),
        "n_pairs_computed": int(mg["computed"].sum()),
        "n_pairs_nonzero_in_screen_not_in_topology": int((mg["screen"] & ~mg["topology"]).sum()),
        "n_pairs_in_topology_zero": int((mg["topology"] & ~mg["mask"]).sum()),
        "muscle_coordinate_pairs": pairs,
        "quadriceps_knee_flex_r_moment_arm_m": quad,
        "quadriceps_note": "the quadriceps insert on the patella; with pf_r LOCKED the patella "
                           "is rigid with the femur, so in OpenSim the vasti have NO knee_flex_r "
                           "moment arm (values above, as computed). The project couples the "
                           "patellofemoral coordinates to flexion; a fair SO comparison needs a "
                           "decision by the lead (see so.quadriceps_note)",
        "wall_time_s": {"screen": mg["t_screen"], "full": mg["t_full"]},
        "n_computeMomentArm_calls_full": mg["n_moment_arm_calls"],
        "keys": ["muscle_names", "mtl_pose_index", "mtl_pose_time",
                 "mtl_poses (poses x mtl_pose_coordinate_names)", "mtl_lengths (poses x muscles)",
                 "moment_arm_coordinate_names", "moment_arms (poses x muscles x coordinates)",
                 "moment_arm_mask (muscles x coordinates)", "moment_arm_computed"],
    }

    # ---- e. static optimisation
    if not args.skip_so:
        so_t0 = id_t0 if args.so_start is None else max(id_t0, args.so_start)
        so_t1 = id_t1 if args.so_end is None else min(id_t1, args.so_end)
        reserves_file, reserve_changes = cfg["reserves"], {}
        if args.so_unspanned_reserve_optimal_force and args.so_unspanned_reserve_optimal_force > 0:
            spanned = {free[k] for k in np.flatnonzero(mg["mask"].any(axis=0))}
            reserves_file = workdir / f"{cfg['reserves'].stem}_unspanned_scaled.xml"
            reserve_changes = scale_unspanned_reserves(cfg["reserves"], reserves_file, spanned,
                                                       args.so_unspanned_reserve_optimal_force)
        load["so"] = os.getloadavg()[0]
        lp = log.start("so")
        err = None
        try:
            t_so = run_so(model_so, reserves_file, workdir / "ik.mot", ext_loads, workdir,
                          so_t0, so_t1, args.so_convergence, args.so_max_iterations)
        except Exception as exc:  # record and continue: failures are results here
            t_so, err = float("nan"), f"{type(exc).__name__}: {exc}"
            summary["failures"].append(f"static optimisation raised {err}")
        finally:
            log.stop()
        frames, failed, stamps, messages, reasons = so_frame_log(parse_log(lp))
        so_summary = {
            "tool": "AnalyzeTool + StaticOptimization",
            "time_range": [so_t0, so_t1],
            "frame_range_note": "whole ID time range" if args.so_start is None and
                                args.so_end is None else "limited by --so-start/--so-end",
            "activation_exponent": SO_ACTIVATION_EXPONENT,
            "use_muscle_physiology": SO_USE_MUSCLE_PHYSIOLOGY,
            "optimizer_convergence_criterion": args.so_convergence,
            "optimizer_max_iterations": args.so_max_iterations,
            "optimizer_settings_note": "StaticOptimization convergence_criterion (Ipopt tol) and "
                                       "max_iterations, set with --so-convergence / "
                                       "--so-max-iterations (OpenSim GUI defaults 1e-4 and 100, "
                                       "which stop short of the optimum; see SO_CONVERGENCE "
                                       "in the script)",
            "step_interval": 1,
            "solve_for_equilibrium_for_auxiliary_states": False,
            "lowpass_cutoff_frequency_for_coordinates_hz": LOWPASS_HZ,
            "reserve_actuators": cfg["reserves"].name,
            "reserve_actuators_file_used": reserves_file.name,
            "unspanned_reserve_optimal_force": (args.so_unspanned_reserve_optimal_force
                                                if reserve_changes else None),
            "unspanned_reserves_changed": reserve_changes,
            "unspanned_reserve_note": "reserves of coordinates no muscle spans are alone in their "
                                      "equations: their generalised force equals the ID force "
                                      "whatever their optimal force, so changing it rescales "
                                      "OpenSim's problem (Ipopt) without changing the muscle "
                                      "solution; so_reserve_forces are comparable, "
                                      "so_reserve_controls of these reserves scale with it",
            "replace_force_set": False,
            "ligaments": f"removed ({ed_so['removed'].get(LIGAMENT_ELEMENT, 0)} "
                         f"{LIGAMENT_ELEMENT})",
            "locked_coordinates": "excluded from the SO equations by OpenSim (locked)",
            "quadriceps_note": "pf_r locked: the quadriceps cannot produce knee_flex_r moment in "
                               "this OpenSim model, so knee extension moment must come from "
                               "other muscles or knee_flex_r_reserve; recorded as is",
            "error": err,
        }
        force_file = workdir / "so_StaticOptimization_force.sto"
        act_file = workdir / "so_StaticOptimization_activation.sto"
        if force_file.exists() and act_file.exists():
            ft, flab, fdat = read_sto(force_file)
            at_, alab, adat = read_sto(act_file)
            mn = mg["muscle_names"]
            reserve_labels = [l for l in alab if l not in mn]  # actuators other than muscles
            so_time = ft
            perf = np.full(len(so_time), np.nan)
            viol = np.full(len(so_time), np.nan)
            for tt, p, v in frames:
                i = int(np.argmin(np.abs(so_time - tt)))
                perf[i], viol[i] = p, v
            fail_mask = np.zeros(len(so_time), bool)
            for tt in failed:
                fail_mask[int(np.argmin(np.abs(so_time - tt)))] = True
            per_frame = np.diff(np.array(stamps)) if len(stamps) > 1 else np.array([])
            arrays.update(
                so_time=so_time,
                so_forces=select_columns(flab, fdat, mn),
                so_activations=select_columns(alab, adat, mn),
                so_reserve_names=np.array(reserve_labels),
                so_reserve_forces=select_columns(flab, fdat, reserve_labels),
                so_reserve_controls=select_columns(alab, adat, reserve_labels),
                so_performance=perf, so_constraint_violation=viol, so_failed=fail_mask,
                so_frame_wall_s=per_frame,
            )
            top_res = np.abs(arrays["so_reserve_forces"]).max(axis=0)
            order = np.argsort(-top_res)[:8]
            peak = arrays["so_forces"].max(axis=0)
            porder = np.argsort(-peak)[:8]
            so_summary.update({
                "n_frames": int(len(so_time)),
                "n_frames_failed": int(fail_mask.sum()),
                "failed_times": [float(t) for t in so_time[fail_mask]],
                "failure_reasons": reasons,
                "n_failed_frames_with_foot_contact": int(sum(
                    any(a <= t <= b for iv in contact.values() for a, b in iv)
                    for t in so_time[fail_mask])),
                "n_failed_frames_without_foot_contact": int(sum(
                    not any(a <= t <= b for iv in contact.values() for a, b in iv)
                    for t in so_time[fail_mask])),
                "failure_note": "OpenSim prints 'could not find a solution' when Ipopt stops "
                                "(e.g. maximum iterations); it still records that frame's last "
                                "iterate, flagged in so_failed",
                "constraint_violation": {"median": float(np.nanmedian(viol)) if frames else None,
                                         "max": float(np.nanmax(viol)) if frames else None},
                "peak_muscle_forces_N": {mn[i]: float(peak[i]) for i in porder},
                "peak_abs_reserve_N_or_Nm": {reserve_labels[i]: float(top_res[i]) for i in order},
                "wall_time_s": t_so,
                "per_frame_ms_mean": 1e3 * t_so / max(1, len(so_time)),
                f"n_frames_constraint_violation_above_{SO_VIOLATION_FLAG:g}": int(
                    (viol > SO_VIOLATION_FLAG).sum()),
                "times_constraint_violation_above_flag": [
                    float(t) for t in so_time[viol > SO_VIOLATION_FLAG]][:200],
                "per_frame_ms_from_log": ({"mean": 1e3 * float(np.mean(per_frame)),
                                           "median": 1e3 * float(np.median(per_frame)),
                                           "p95": 1e3 * float(np.percentile(per_frame, 95)),
                                           "max": 1e3 * float(per_frame.max())}
                                          if len(per_frame) else None),
                "per_frame_ms_from_log_note": "differences of consecutive per-frame log "
                                              "timestamps (ms resolution), i.e. without the "
                                              "tool's set-up (model load, filtering, splines) "
                                              "that per_frame_ms_mean includes",
                "log_warnings": messages[:20], "n_log_warnings": len(messages),
                "log_warnings_note": "'Coordinate.setValue: coordinate X is locked' warnings "
                                     "(AnalyzeTool setting locked coordinates) are not listed",
                "keys": ["so_time", "so_forces (frames x muscle_names, N)",
                         "so_activations (frames x muscle_names)", "so_reserve_names",
                         "so_reserve_forces", "so_reserve_controls", "so_performance",
                         "so_constraint_violation", "so_failed", "so_frame_wall_s"],
            })
            if fail_mask.any():
                summary["failures"].append(
                    f"static optimisation failed at {int(fail_mask.sum())} of {len(so_time)} "
                    "frames (so_failed)")
        else:
            summary["failures"].append("static optimisation wrote no results")
        summary["so"] = so_summary

    summary["timings_s"] = {
        "ik": summary["ik"]["wall_time_s"], "id": summary["id"]["wall_time_s"],
        "muscle_geometry": mg["t_screen"] + mg["t_full"],
        "so": summary.get("so", {}).get("wall_time_s"),
        "so_per_frame_ms": summary.get("so", {}).get("per_frame_ms_mean"),
        "total_script": time.perf_counter() - t_start,
        "note": f"wall clock on this machine ({os.cpu_count()} cores; OpenSim tools run "
                "single-threaded); other jobs on the machine slow them down, see "
                "load_average_1min",
        "load_average_1min": {**load, "end": os.getloadavg()[0]},
    }
    timing_keys = ["ik", "id", "muscle_geometry", "so", "total_script"]
    arrays["timing_names"] = np.array(timing_keys)
    arrays["timing_wall_s"] = np.array([np.nan if summary["timings_s"][k] is None
                                        else summary["timings_s"][k] for k in timing_keys])

    tmp_npz = out.with_name(out.stem + ".tmp.npz")
    np.savez_compressed(tmp_npz, **arrays)
    os.replace(tmp_npz, out)
    summary["outputs"]["npz_bytes"] = out.stat().st_size
    summary["npz_keys"] = {k: list(v.shape) for k, v in arrays.items()}
    tmp_json = json_path.with_name(json_path.name + ".tmp")
    tmp_json.write_text(json.dumps(summary, indent=1, default=float) + "\n")
    os.replace(tmp_json, json_path)
    print(json.dumps({"out": str(out), "timings_s": summary["timings_s"],
                      "failures": summary["failures"]}, indent=1))


if __name__ == "__main__":
    main()
