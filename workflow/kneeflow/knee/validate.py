"""Checks of a knee model's input before any simulation, each failing with one clear message.

* contact meshes that do not overlap the joint region (at the model's default pose, some casting
  triangles must lie within ``joint_region_m`` of the target surface);
* inward-facing normals (near contact, casting normals must point towards the target surface
  and the target's out of it: the casting normals against the target's distance-field gradient);
* ligament strands attached away from their bone (each attachment within ``attachment_tol_m``
  of the bone meshes of its body, when the model carries bone meshes);
* a prescribed flexion outside the flexion coordinate's range.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import SurfaceQuery
from ..meshio import load_mesh
from ..ms.kinematics import rigid_inverse

JOINT_REGION_M = 0.01
ATTACHMENT_TOL_M = 0.01


def check_contact_geometry(knee, joint_region_m: float = JOINT_REGION_M) -> dict:
    """Contact meshes overlap the joint region and face each other, at the default pose."""
    posture_q = knee.coordinate_matrix(knee.osim.coordinates[knee.flexion].default_value,
                                       knee.default_secondary()[None])
    poses = {b: T[0] for b, T in knee.poses(posture_q).items()}
    report = {}
    for pair in knee.contacts:
        model = pair.model
        centres = getattr(model, "centres_m", None)
        normals = getattr(model, "normals", None)
        target = getattr(model, "target", None)
        if centres is None or normals is None or target is None:
            continue
        X = rigid_inverse(poses[pair.target_body] @ pair.target_in_body) @ (poses[pair.casting_body] @ pair.casting_in_body)
        points = centres @ X[:3, :3].T + X[:3, 3]
        distance, gradient = target(points, gradient=True)
        near = np.abs(distance) < joint_region_m
        band = getattr(target, "band_m", np.inf)
        if not near.any() or np.min(np.abs(distance)) >= band:
            raise InputError(knee.source, f"contact {pair.name}",
                             f"casting and target meshes within {joint_region_m * 1e3:.0f} mm of each other at "
                             "the default pose (the joint region)",
                             f"nearest casting triangle {np.min(np.abs(distance)) * 1e3:.1f} mm or more from the target")
        n_target = normals[near] @ X[:3, :3].T
        facing = float(np.mean(np.einsum("ij,ij->i", n_target, gradient[near])))
        if facing > 0:
            raise InputError(knee.source, f"contact {pair.name} normals",
                             "casting normals pointing towards the target surface and target normals pointing "
                             "out of its body (one of the two meshes is inside out)",
                             f"mean cosine between casting normals and the target's outward normal {facing:+.2f} "
                             "(expected near -1)")
        report[pair.name] = {"casting_triangles_in_joint_region": int(near.sum()), "facing_cosine": facing}
    return report


def check_ligament_attachments(knee, folders: list[Path], tol_m: float = ATTACHMENT_TOL_M) -> dict:
    """Every strand attachment within ``tol_m`` of its body's bone meshes (display geometry).

    Bodies without bone meshes (or whose meshes are not found) are not checked (reported).
    """
    queries, unchecked = {}, []
    for body in {knee.femur, knee.tibia, knee.patella}:
        meshes = []
        for geom in knee.osim.bodies[body].geometry:
            if not geom.mesh_file:
                continue
            path = next((f / geom.mesh_file for f in folders if (f / geom.mesh_file).is_file()), None)
            if path is None:
                continue
            mesh = load_mesh(path, units="m", field=f"{body} geometry")
            frame = knee.osim.frame(geom.frame).transform if geom.frame in knee.osim.frames else np.eye(4)
            mesh.apply_transform(np.diag([*np.asarray(geom.scale_factors, float), 1.0]))
            mesh.apply_transform(frame)
            meshes.append(mesh)
        if meshes:
            import trimesh
            queries[body] = SurfaceQuery(trimesh.util.concatenate(meshes))
        else:
            unchecked.append(body)
    far = []
    for name in knee.strands.names:
        points = knee.osim.ligaments[name].path.points
        for point in (points[0], points[-1]):        # origin and insertion (via points may sit off the bone)
            if point.body not in queries or point.type != "PathPoint":
                continue
            local = point.frame_in_body[:3, :3] @ point.location + point.frame_in_body[:3, 3]
            d = float(queries[point.body].distance(local[None])[0])
            if d > tol_m:
                far.append((name, point.body, d))
    if far:
        listing = "; ".join(f"{n} on {b} {d * 1e3:.1f} mm" for n, b, d in far[:10])
        raise InputError(knee.source, "ligament attachments",
                         f"every strand attached within {tol_m * 1e3:.0f} mm of its bone's surface",
                         f"{len(far)} attachment(s) off the bone: {listing}")
    return {"checked_bodies": sorted(queries), "unchecked_bodies": sorted(unchecked)}


def check_flexion_range(knee, flexion_rad) -> None:
    """Prescribed flexion angles within the flexion coordinate's range."""
    lo, hi = knee.osim.coordinates[knee.flexion].range
    values = np.atleast_1d(np.asarray(flexion_rad, dtype=float))
    bad = values[(values < lo - 1e-9) | (values > hi + 1e-9)]
    if bad.size:
        raise InputError(knee.source, f"prescribed {knee.flexion}",
                         f"flexion within the coordinate's range {np.rad2deg(lo):.1f} to {np.rad2deg(hi):.1f} deg",
                         f"{np.rad2deg(bad[0]):.1f} deg (an unreachable pose)")
