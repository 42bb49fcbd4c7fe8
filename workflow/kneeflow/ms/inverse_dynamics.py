"""Inverse dynamics of an OpenSim model with PyBullet, ground reactions included.

``inverse_dynamics(model, time_s, q, ground_reactions)`` returns an :class:`IDResult`: the
generalized force of every coordinate at every frame (N m for rotational, N for translational
coordinates; OpenSim's ``<coordinate>_moment`` / ``<coordinate>_force``), the ground joint's
(pelvis') six generalized forces as residual forces and moments, the filtered coordinates with
their rates and accelerations, and a record of the processing.

Processing (chosen to reproduce OpenSim 4.x's InverseDynamicsTool as closely as practical):

1. **Resampling.** The Butterworth filter needs uniform samples. When the input times are not
   uniform (steps differing by more than 1e-9 s, e.g. TRC times rounded to 1 ms), the
   coordinates are first interpolated onto the uniform grid spanning the same time with the same
   number of samples, by a quintic interpolating spline (OpenSim resamples with a quintic spline
   too, ``Storage::resample(dtmin, 5)``, at the *smallest* step instead).
2. **Padding and low-pass filter.** As OpenSim (``Storage::pad(n/2)``): each coordinate is
   extended by ``n // 2`` samples at both ends by odd reflection about the end values
   (``2 q[0] - q[k]``), which keeps value and slope, and then low-pass filtered with
   :func:`kneeflow.ms.signal.butterworth_lowpass` (zero-lag, forward-backward) at ``cutoff_hz``
   with ``filter_order`` (default 3: OpenSim's ``Signal::LowpassIIR`` is a 3rd-order
   Butterworth run forward and backward, -6 dB at the cutoff). ``cutoff_hz=None`` or <= 0: no
   padding and no filtering (OpenSim's ``lowpass_cutoff_frequency_for_coordinates = -1``).
3. **Derivatives.** ``derivative="spline"`` (default): a quintic interpolating spline with
   natural end conditions (q''' = q'''' = 0) through the padded, filtered samples,
   differentiated analytically and evaluated at the output times. OpenSim's ID tool fits
   ``GCVSplineSet(5, coordinates)`` (Woltring's GCVSPL, zero error variance, which is the
   natural quintic *interpolating* spline) to the padded, filtered storage and differentiates
   it, so this is the same construction. ``derivative="central"``: second-order central
   differences of the filtered samples (``numpy.gradient`` with second-order ends, and the
   three-point second difference), then interpolated to the output times by a cubic spline.
4. **Dynamics.** Axis values by the chain rule (:mod:`kneeflow.ms.multibody`), PyBullet
   ``calculateInverseDynamics`` per frame in axis space with ``gravity`` (set on the client for
   the call and restored after), minus the external loads' generalized forces J^T F: each load's
   force at its point and its free torque (ground frame) are transferred to the origin of the link
   frame carrying its body and multiplied by the translational and rotational Jacobians of that
   frame (``calculateJacobian``). Axis forces map back to coordinates exactly,
   tau_q = sum over the axes driven by q of f'(q) tau_axis.
5. **Loads.** Ground reactions are *not* filtered (as in OpenSim's ID tool; filter them first if
   wanted). A load with its own time base (``AppliedLoad.time_s``, e.g. 1200 Hz force plates) is
   interpolated to the output times by a natural cubic interpolating spline (OpenSim's
   ``ExternalForce`` uses ``GCVSpline(3)`` with zero variance, the same spline); linear
   extrapolation beyond its ends.

Coordinates are in radians and metres, in ``model.coordinate_names`` order unless
``coordinate_names`` names the columns. Coordinate-coupler constraints are ignored (OpenSim's ID
ignores constraints too): every coordinate is taken as given.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.interpolate import CubicSpline, make_interp_spline

from ..errors import InputError
from .osim import OsimModel
from .signal import butterworth_lowpass

__all__ = ["AppliedLoad", "IDResult", "inverse_dynamics", "loads_from_external_loads",
           "filter_coordinates"]


@dataclass
class AppliedLoad:
    """An external load on a body, in ground: force (N) at ``point`` (m) plus a free torque (N m).

    Arrays are (m, 3). ``time_s`` (m,) gives their own time base (interpolated to the ID frames);
    ``None`` means they are sampled at the ID frames.
    """

    body: str
    force: np.ndarray
    point: np.ndarray
    torque: np.ndarray
    time_s: np.ndarray | None = None
    name: str = ""


@dataclass
class IDResult:
    """Inverse-dynamics results (see the module notes)."""

    time_s: np.ndarray                      # (n,)
    coordinate_names: list[str]
    generalized_forces: np.ndarray          # (n, c) N m or N, model coordinate order
    units: list[str]                        # "N m" | "N" per coordinate
    residual_coordinates: list[str]         # the ground joint's coordinates (pelvis)
    q: np.ndarray                           # (n, c) filtered coordinates used
    qdot: np.ndarray
    qddot: np.ndarray
    axis_forces: np.ndarray                 # (n, ndof) PyBullet axis generalized forces
    axis_names: list[str]                   # "<joint>/<axis>"
    processing: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        """OpenSim's ID column labels: ``<coordinate>_moment`` or ``<coordinate>_force``."""
        return [f"{c}_{'moment' if u == 'N m' else 'force'}"
                for c, u in zip(self.coordinate_names, self.units)]

    def column(self, name: str) -> np.ndarray:
        """Generalized force of one coordinate (by coordinate name or OpenSim label)."""
        if name in self.coordinate_names:
            return self.generalized_forces[:, self.coordinate_names.index(name)]
        labels = self.labels
        if name in labels:
            return self.generalized_forces[:, labels.index(name)]
        raise KeyError(name)

    @property
    def residuals(self) -> dict[str, np.ndarray]:
        return {c: self.column(c) for c in self.residual_coordinates}

    @property
    def residual_force_names(self) -> list[str]:
        return [c for c in self.residual_coordinates
                if self.units[self.coordinate_names.index(c)] == "N"]

    @property
    def residual_moment_names(self) -> list[str]:
        return [c for c in self.residual_coordinates
                if self.units[self.coordinate_names.index(c)] == "N m"]

    @property
    def residual_forces(self) -> np.ndarray:
        """(n, k) generalized forces (N) of the ground joint's translational coordinates."""
        return np.stack([self.column(c) for c in self.residual_force_names], axis=1) \
            if self.residual_force_names else np.zeros((self.time_s.size, 0))

    @property
    def residual_moments(self) -> np.ndarray:
        """(n, k) generalized forces (N m) of the ground joint's rotational coordinates."""
        return np.stack([self.column(c) for c in self.residual_moment_names], axis=1) \
            if self.residual_moment_names else np.zeros((self.time_s.size, 0))


# ---------------------------------------------------------------------------------------------
# loads
# ---------------------------------------------------------------------------------------------


def loads_from_external_loads(storage, forces, model: OsimModel | None = None) -> list[AppliedLoad]:
    """:class:`AppliedLoad` list from a force storage and its ExternalLoads records
    (:func:`kneeflow.ms.motion_io.read_storage`, :func:`~kneeflow.ms.motion_io.read_external_loads`),
    on the storage's own time base. Disabled forces are left out; forces or points expressed in a
    body other than ground are an InputError (only ground-frame data are supported here)."""
    from .motion_io import ground_reactions

    enabled = [f for f in forces if f.enabled]
    for f in enabled:
        for tag, value in (("force_expressed_in_body", f.force_expressed_in_body),
                           ("point_expressed_in_body", f.point_expressed_in_body)):
            if value.rstrip("/").rsplit("/", 1)[-1] != "ground":
                raise InputError(storage.source, f"ExternalForce {f.name!r} <{tag}>",
                                 "ground (loads expressed in a body frame are not supported)", repr(value))
    data = ground_reactions(storage, enabled)
    out = []
    for f in enabled:
        body = f.applied_to_body.rstrip("/").rsplit("/", 1)[-1]
        if model is not None and body not in model.bodies and body != model.ground.name:
            raise InputError(storage.source, f"ExternalForce {f.name!r} <applied_to_body>",
                             f"a body of model {model.name}", repr(f.applied_to_body))
        force, point, torque = data[f.name]
        out.append(AppliedLoad(body=body, force=force, point=point, torque=torque,
                               time_s=np.asarray(storage.time_s, dtype=float), name=f.name))
    return out


def _as_loads(ground_reactions, model: OsimModel, n: int) -> list[AppliedLoad]:
    if ground_reactions is None:
        return []
    if isinstance(ground_reactions, AppliedLoad):
        ground_reactions = [ground_reactions]
    if isinstance(ground_reactions, Mapping):
        loads = []
        for body, value in ground_reactions.items():
            if isinstance(value, AppliedLoad):
                loads.append(value)
                continue
            try:
                force, point, torque = value
            except (TypeError, ValueError):
                raise InputError(None, f"ground_reactions[{body!r}]", "(force, point, torque) arrays",
                                 type(value).__name__) from None
            loads.append(AppliedLoad(body=str(body), force=force, point=point, torque=torque, name=str(body)))
    else:
        loads = list(ground_reactions)
    out = []
    for load in loads:
        if not isinstance(load, AppliedLoad):
            raise InputError(None, "ground_reactions", "AppliedLoad records or {body: (force, point, torque)}",
                             type(load).__name__)
        if load.body not in model.bodies and load.body != model.ground.name:
            raise InputError(None, f"ground_reactions body of {load.name or load.body!r}",
                             f"a body of model {model.name}", repr(load.body))
        arrays = []
        m = None
        for what in ("force", "point", "torque"):
            a = np.asarray(getattr(load, what), dtype=float)
            if a.ndim == 1 and a.size == 3:
                a = np.broadcast_to(a, (n if load.time_s is None else len(load.time_s), 3))
            if a.ndim != 2 or a.shape[1] != 3:
                raise InputError(None, f"{what} of load {load.name or load.body!r}", "an (m, 3) array",
                                 f"shape {a.shape}")
            if m is None:
                m = a.shape[0]
            elif a.shape[0] != m:
                raise InputError(None, f"{what} of load {load.name or load.body!r}",
                                 f"{m} rows like the force", f"{a.shape[0]}")
            arrays.append(a.astype(float, copy=True))
        force, point, torque = arrays
        unloaded = ~np.isfinite(point).all(axis=1) & (np.abs(np.nan_to_num(force)).max(axis=1) == 0)
        point[unloaded] = 0.0                 # an undefined centre of pressure without force
        for what, a in (("force", force), ("point", point), ("torque", torque)):
            if not np.isfinite(a).all():
                raise InputError(None, f"{what} of load {load.name or load.body!r}", "finite values",
                                 "NaN or Inf")
        t = None
        if load.time_s is not None:
            t = np.asarray(load.time_s, dtype=float).reshape(-1)
            if t.size != m:
                raise InputError(None, f"time_s of load {load.name or load.body!r}", f"{m} times", t.size)
            if t.size > 1 and not np.all(np.diff(t) > 0):
                raise InputError(None, f"time_s of load {load.name or load.body!r}",
                                 "strictly increasing times", "not increasing")
        elif m != n:
            raise InputError(None, f"load {load.name or load.body!r}",
                             f"{n} rows (one per frame) or its own time_s", f"{m} rows")
        out.append(AppliedLoad(load.body, force, point, torque, t, load.name))
    return out


def _interp_linear_ends(t, y, at):
    """Natural cubic spline interpolation (OpenSim's GCVSpline(3), zero variance) of y (m, k) at
    ``at``, linear extrapolation with the end slopes."""
    if t.size < 4:
        return np.stack([np.interp(at, t, y[:, k]) for k in range(y.shape[1])], axis=1)
    cs = CubicSpline(t, y, bc_type="natural", axis=0)
    out = cs(at)
    lo, hi = at < t[0], at > t[-1]
    if lo.any():
        out[lo] = y[0] + (at[lo] - t[0])[:, None] * cs(t[0], 1)
    if hi.any():
        out[hi] = y[-1] + (at[hi] - t[-1])[:, None] * cs(t[-1], 1)
    return out


def _loads_at(load: AppliedLoad, at: np.ndarray, frame_times: np.ndarray):
    if load.time_s is None:
        if at is frame_times or (at.size == frame_times.size and np.array_equal(at, frame_times)):
            return load.force, load.point, load.torque
        t = frame_times
    else:
        t = load.time_s
    stacked = np.hstack([load.force, load.point, load.torque])
    vals = _interp_linear_ends(t, stacked, at)
    return vals[:, 0:3], vals[:, 3:6], vals[:, 6:9]


# ---------------------------------------------------------------------------------------------
# coordinates: resample, pad, filter, differentiate
# ---------------------------------------------------------------------------------------------

def _natural5(y: np.ndarray):
    """Natural end conditions of a quintic spline (third and fourth derivatives zero)."""
    z = np.zeros(y.shape[1:])
    return ([(3, z), (4, z)], [(3, z), (4, z)])


def _opensim_pad(y: np.ndarray, npad: int) -> np.ndarray:
    """OpenSim ``Signal::Pad``: odd reflection about the end samples, ``npad`` at each end."""
    if npad <= 0:
        return y
    head = 2.0 * y[0] - y[npad:0:-1]
    tail = 2.0 * y[-1] - y[-2:-npad - 2:-1]
    return np.concatenate([head, y, tail], axis=0)


def filter_coordinates(time_s, q, cutoff_hz=6.0, filter_order: int = 3, derivative: str = "spline",
                       output_time_s=None, source=None):
    """Filtered coordinates and their first and second time derivatives (module notes, 1-3).

    ``q`` (n, c). Returns ``(q_f, qdot, qddot, report)`` at ``output_time_s`` (default the input
    times), each (m, c), and a dict describing what was done.
    """
    t = np.asarray(time_s, dtype=float).reshape(-1)
    Q = np.asarray(q, dtype=float)
    if Q.ndim != 2 or Q.shape[0] != t.size:
        raise InputError(source, "q", f"an (n_frames, n_coordinates) array with n_frames = {t.size}",
                         f"shape {Q.shape}")
    if t.size < 6:
        raise InputError(source, "time_s", "at least 6 frames (quintic spline)", t.size)
    if not np.isfinite(t).all() or not np.all(np.diff(t) > 0):
        raise InputError(source, "time_s", "finite, strictly increasing times", "not increasing")
    if not np.isfinite(Q).all():
        bad = np.argwhere(~np.isfinite(Q))[0]
        raise InputError(source, "q", "finite coordinate values (fill gaps first)",
                         f"NaN/Inf at frame {bad[0]}, column {bad[1]}")
    if derivative not in ("spline", "central"):
        raise InputError(source, "derivative", "'spline' or 'central'", repr(derivative))
    out_t = t if output_time_s is None else np.asarray(output_time_s, dtype=float).reshape(-1)
    if out_t.size and (out_t.min() < t[0] - 1e-9 or out_t.max() > t[-1] + 1e-9):
        raise InputError(source, "output_time_s", f"times within the data, {t[0]:g}-{t[-1]:g} s",
                         f"{out_t.min():g}-{out_t.max():g} s")
    n = t.size
    dt = (t[-1] - t[0]) / (n - 1)
    report = {"n_input_frames": int(n), "rate_hz": 1.0 / dt, "derivative": derivative}
    steps = np.diff(t)
    resampled = bool(np.abs(steps - dt).max() > 1e-9)
    grid = t[0] + dt * np.arange(n)
    grid[-1] = t[-1]
    if resampled:
        Q = make_interp_spline(t, Q, k=5, bc_type=_natural5(Q), axis=0)(grid)
        report["resampled"] = {"method": "quintic interpolating spline (natural ends)",
                               "uniform_step_s": dt, "max_step_deviation_s": float(np.abs(steps - dt).max())}
    else:
        report["resampled"] = None
    filtering = cutoff_hz is not None and float(cutoff_hz) > 0
    if filtering:
        npad = n // 2
        Qp = _opensim_pad(Q, npad)
        tp = t[0] + dt * np.arange(-npad, n + npad)
        tp[npad:npad + n] = grid
        Qf, frep = butterworth_lowpass(Qp, 1.0 / dt, float(cutoff_hz), order=filter_order, axis=0,
                                       return_report=True, source=source)
        frep = {k: v for k, v in frep.items() if k != "unfiltered_runs"}
        report["filter"] = frep
        report["padding"] = {"method": "odd reflection about the end samples (OpenSim Signal::Pad)",
                             "samples_each_end": int(npad)}
    else:
        npad = 0
        Qf, tp = Q, grid
        report["filter"] = None
        report["padding"] = None
    if derivative == "spline":
        spl = make_interp_spline(tp, Qf, k=5, bc_type=_natural5(Qf), axis=0)
        q0, q1, q2 = spl(out_t), spl(out_t, 1), spl(out_t, 2)
        report["spline"] = "quintic interpolating spline, natural ends (q''' = q'''' = 0), " \
                           "through the padded filtered samples (as OpenSim's GCVSplineSet(5))"
    else:
        h = dt
        d1 = np.gradient(Qf, h, axis=0, edge_order=2)
        d2 = np.empty_like(Qf)
        d2[1:-1] = (Qf[2:] - 2.0 * Qf[1:-1] + Qf[:-2]) / (h * h)
        d2[0] = (2 * Qf[0] - 5 * Qf[1] + 4 * Qf[2] - Qf[3]) / (h * h)
        d2[-1] = (2 * Qf[-1] - 5 * Qf[-2] + 4 * Qf[-3] - Qf[-4]) / (h * h)
        core = slice(npad, npad + n)
        if out_t is t and not resampled:
            q0, q1, q2 = Qf[core], d1[core], d2[core]
        else:
            q0, q1, q2 = (CubicSpline(grid, a[core], axis=0)(out_t) for a in (Qf, d1, d2))
    return q0, q1, q2, report


# ---------------------------------------------------------------------------------------------
# inverse dynamics
# ---------------------------------------------------------------------------------------------


def _ground_coordinates(model: OsimModel) -> list[str]:
    ground = model.ground.name
    out = []
    for name in model.joint_order:
        joint = model.joints[name]
        if ground in (joint.parent_body, joint.child_body):
            out += [c for c in joint.coordinates if c not in out]
    return out


def inverse_dynamics(model: OsimModel, time_s, q, ground_reactions=None, gravity=(0.0, -9.80665, 0.0),
                     cutoff_hz=6.0, *, filter_order: int = 3, derivative: str = "spline",
                     coordinate_names: Sequence[str] | None = None, output_time_s=None,
                     multibody=None, client: int | None = None, source=None) -> IDResult:
    """Generalized forces of every coordinate (module notes).

    Parameters
    ----------
    model: the :class:`~kneeflow.ms.osim.OsimModel`.
    time_s: (n,) frame times (s), strictly increasing.
    q: (n, c) coordinates (rad, m), columns in ``coordinate_names`` order (default the model's).
    ground_reactions: ``None``, a list of :class:`AppliedLoad` (see
        :func:`loads_from_external_loads`), or ``{body: (force, point, torque)}`` with (n, 3)
        arrays in ground sampled at the frames.
    gravity: (3,) m/s^2 in ground; ``None`` takes the model's.
    cutoff_hz, filter_order, derivative: coordinate processing (module notes, 2-3).
    output_time_s: times at which to evaluate (default ``time_s``), within the data.
    multibody: a :class:`~kneeflow.ms.multibody.Multibody` of ``model`` to reuse; otherwise one is
        built in ``client`` (default: a new DIRECT PyBullet client, disconnected at the end).
    """
    import pybullet as p

    from .multibody import build_multibody

    timing = {}
    t_start = time.perf_counter()
    names = list(model.coordinate_names)
    cols = names if coordinate_names is None else list(coordinate_names)
    Q = np.asarray(q, dtype=float)
    if Q.ndim != 2 or Q.shape[1] != len(cols):
        raise InputError(source, "q", f"an (n_frames, {len(cols)}) array of coordinates", f"shape {Q.shape}")
    missing = [c for c in names if c not in cols]
    if missing:
        raise InputError(source, "coordinate_names", f"every coordinate of model {model.name}",
                         "missing " + ", ".join(missing[:8]) + (" ..." if len(missing) > 8 else ""))
    Q = Q[:, [cols.index(c) for c in names]]
    t = np.asarray(time_s, dtype=float).reshape(-1)
    g = np.asarray(model.gravity if gravity is None else gravity, dtype=float).reshape(-1)
    if g.size != 3 or not np.isfinite(g).all():
        raise InputError(source, "gravity", "three finite numbers (m/s^2)", repr(gravity))

    q_f, qd, qdd, report = filter_coordinates(t, Q, cutoff_hz, filter_order, derivative, output_time_s,
                                              source)
    out_t = t if output_time_s is None else np.asarray(output_time_s, dtype=float).reshape(-1)
    loads = _as_loads(ground_reactions, model, t.size)
    timing["coordinates_s"] = time.perf_counter() - t_start

    own_client = False
    if multibody is None:
        if client is None:
            client = p.connect(p.DIRECT)
            own_client = True
        t0 = time.perf_counter()
        mb = build_multibody(model, client)
        timing["build_s"] = time.perf_counter() - t0
    else:
        mb = multibody
        client = mb.client
    try:
        t0 = time.perf_counter()
        s, sd, sdd = mb.axis_values(q_f, qd, qdd)
        m = out_t.size
        # loads, per body, transferred to the origin of the body's link frame
        wrenches: dict[str, list[np.ndarray]] = {}
        frames = mb.link_transforms(s) if loads else None
        for load in loads:
            link = mb.body_link[load.body]
            if link < 0:
                continue                        # a load on ground does nothing
            f, pt, tq = _loads_at(load, out_t, t)
            o = frames[:, link, :3, 3]
            w = wrenches.setdefault(load.body, [np.zeros((m, 3)), np.zeros((m, 3))])
            w[0] += f
            w[1] += tq + np.cross(pt - o, f)
        timing["loads_s"] = time.perf_counter() - t0

        params = p.getPhysicsEngineParameters(physicsClientId=client)
        old_g = (params["gravityAccelerationX"], params["gravityAccelerationY"], params["gravityAccelerationZ"])
        p.setGravity(float(g[0]), float(g[1]), float(g[2]), physicsClientId=client)
        t0 = time.perf_counter()
        tau_axis = np.empty((m, mb.n_dofs))
        zeros = [0.0] * mb.n_dofs
        body_id = mb.body_id
        links = {b: mb.body_link[b] for b in wrenches}
        try:
            for i in range(m):
                si = s[i].tolist()
                tau = np.asarray(p.calculateInverseDynamics(body_id, si, sd[i].tolist(), sdd[i].tolist(),
                                                            physicsClientId=client))
                for body, (F, M) in wrenches.items():
                    Fi, Mi = F[i], M[i]
                    if not (Fi.any() or Mi.any()):
                        continue
                    lin, ang = p.calculateJacobian(body_id, links[body], [0.0, 0.0, 0.0], si, zeros, zeros,
                                                   physicsClientId=client)
                    tau = tau - np.asarray(lin).T @ Fi - np.asarray(ang).T @ Mi
                tau_axis[i] = tau
        finally:
            p.setGravity(*old_g, physicsClientId=client)
        timing["dynamics_s"] = time.perf_counter() - t0
        gen = mb.coordinate_forces(q_f, tau_axis)
        axis_names = [f"{d.joint}/{d.axis}" for d in mb.dofs]
    finally:
        if own_client:
            p.disconnect(client)
    timing["total_s"] = time.perf_counter() - t_start
    timing["per_frame_ms"] = 1e3 * timing["dynamics_s"] / max(1, out_t.size)

    units = ["N m" if model.coordinates[c].motion_type == "rotational" else "N" for c in names]
    for k, c in enumerate(names):
        if model.coordinates[c].motion_type == "coupled":      # OpenSim: by the first axis it drives
            axes = [a for a in model.joints[model.coordinates[c].joint].axes if c in a.coordinates]
            units[k] = "N m" if axes and axes[0].rotation else "N"
    report.update({
        "gravity_m_s2": g.tolist(),
        "cutoff_hz": None if not (cutoff_hz is not None and float(cutoff_hz) > 0) else float(cutoff_hz),
        "filter_order": int(filter_order),
        "loads": [{"name": ld.name, "body": ld.body,
                   "own_time_base": ld.time_s is not None,
                   "interpolation": "natural cubic spline" if ld.time_s is not None else "none",
                   "filtered": False} for ld in loads],
        "n_dofs": mb.n_dofs,
        "engine": f"pybullet calculateInverseDynamics / calculateJacobian (API {p.getAPIVersion()})",
    })
    return IDResult(time_s=out_t.copy(), coordinate_names=names, generalized_forces=gen, units=units,
                    residual_coordinates=_ground_coordinates(model), q=q_f, qdot=qd, qddot=qdd,
                    axis_forces=tau_axis, axis_names=axis_names, processing=report, timing=timing)
