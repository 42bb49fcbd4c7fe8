"""Surface-mesh I/O with validation and repair (trimesh objects, metres inside).

Meshes cross stage boundaries as STL in metres (DESIGN.md). Readers here check
that a mesh exists, parses, is in the units the config says, and, for solids,
is closed; small defects are repaired and reported, larger ones are an
:class:`~kneeflow.errors.InputError`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from .errors import InputError

#: Largest plausible extent (m) of one knee structure or implant, and smallest.
#: Used to catch unit mistakes (a mesh in mm read as metres is ~1000x too big).
MAX_KNEE_STRUCTURE_EXTENT_M = 0.8
MIN_KNEE_STRUCTURE_EXTENT_M = 0.003

_UNIT_SCALE_TO_M = {"m": 1.0, "mm": 1e-3}


#: a vertex coordinate beyond this (in the file's own units: 10 km in metres, 10 m in millimetres
#: is still far beyond) is no unit mix-up but garbage: a corrupt or non-mesh file
CORRUPT_COORDINATE = 1e4


def load_mesh(path: str | os.PathLike, units: str = "m", field: str = "mesh",
              units_from: str = "the unit this file is read in") -> trimesh.Trimesh:
    """Read a triangle mesh (STL/PLY/OBJ), convert ``units`` ("m" or "mm") to metres, check size.
    ``units_from``: where ``units`` came from, for the message of a size that suggests another
    unit (e.g. ``"as set in config: segment.cad_units"``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, field, "an existing mesh file (STL, PLY or OBJ)", "no such file")
    try:
        with np.errstate(invalid="ignore", over="ignore"):   # a corrupt file's values are checked below
            mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:
        raise InputError(path, field, "a readable triangle mesh",
                         f"unreadable file: {type(exc).__name__}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(path, field, "a triangle mesh with at least one face", "no faces")
    if units not in _UNIT_SCALE_TO_M:
        raise InputError(None, "units", "'m' or 'mm'", repr(units))
    if not np.all(np.isfinite(mesh.vertices)) or float(np.max(np.abs(mesh.vertices))) > CORRUPT_COORDINATE:
        raise InputError(path, field, "a valid triangle mesh (STL, PLY or OBJ)",
                         f"coordinates up to {float(np.nanmax(np.abs(mesh.vertices))):.3g} (or not finite): "
                         "a corrupt file or not a mesh")
    mesh.apply_scale(_UNIT_SCALE_TO_M[units])
    extent = float(np.max(mesh.extents))
    if extent > MAX_KNEE_STRUCTURE_EXTENT_M or extent < MIN_KNEE_STRUCTURE_EXTENT_M:
        hint = "millimetres" if extent > MAX_KNEE_STRUCTURE_EXTENT_M else "too small for a knee structure"
        raise InputError(path, f"{field} units",
                         f"coordinates in '{units}' ({units_from}), giving an extent between "
                         f"{MIN_KNEE_STRUCTURE_EXTENT_M * 1e3:.0f} mm and {MAX_KNEE_STRUCTURE_EXTENT_M:.1f} m",
                         f"largest extent {extent:g} m after scaling, which suggests {hint}")
    return mesh


def repair_closed_mesh(mesh: trimesh.Trimesh, path=None, field: str = "mesh",
                       max_hole_edges: int = 64) -> tuple[trimesh.Trimesh, dict]:
    """Return a closed, consistently oriented solid and a report of what was repaired.

    Steps: merge duplicate vertices, drop degenerate and duplicate faces, drop
    components with (near) zero volume, fill holes bounded by at most
    ``max_hole_edges`` edges, fix winding and normals, and union overlapping
    closed components (manifold3d) into one solid. Raises :class:`InputError`
    when the result is still not watertight.
    """
    report: dict = {"input_faces": int(len(mesh.faces)),
                    "input_watertight": bool(mesh.is_watertight),
                    "input_components": 0, "dropped_components": 0,
                    "filled_holes": False, "united_components": 0, "actions": []}
    mesh = mesh.copy()
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    open_loops = _boundary_loop_sizes(mesh)
    if open_loops and max(open_loops) > max_hole_edges:
        raise InputError(path, field, f"a closed surface (holes of at most {max_hole_edges} edges are repaired)",
                         f"open boundaries of {sorted(open_loops, reverse=True)[:5]} edges")
    if not report["input_watertight"] and not open_loops:
        report["actions"].append("merged duplicate vertices and removed degenerate faces")
    parts = mesh.split(only_watertight=False)
    report["input_components"] = len(parts)
    if len(parts) == 0:
        raise InputError(path, field, "a closed surface", "no faces after removing degenerate ones")
    largest = max(abs(p.volume) if p.is_watertight else p.area for p in parts)
    kept = []
    for part in parts:
        tiny = len(part.faces) < 4 or (part.is_watertight and abs(part.volume) < 1e-6 * largest)
        if tiny:
            report["dropped_components"] += 1
            continue
        kept.append(part)
    if report["dropped_components"]:
        report["actions"].append(f"dropped {report['dropped_components']} degenerate component(s)")
    fixed = []
    for part in kept:
        if not part.is_watertight:
            boundary = _boundary_loop_sizes(part)
            if boundary and max(boundary) <= max_hole_edges:
                trimesh.repair.fill_holes(part)
                report["filled_holes"] = True
            if not part.is_watertight:
                raise InputError(path, field, "a closed surface (holes of at most "
                                 f"{max_hole_edges} edges are repaired)",
                                 f"a component with {len(part.faces)} faces and open boundaries of "
                                 f"{sorted(boundary, reverse=True)[:5]} edges")
        trimesh.repair.fix_winding(part)
        trimesh.repair.fix_normals(part)
        if part.volume < 0:
            part.invert()
        fixed.append(part)
    if open_loops:
        report["filled_holes"] = True
        report["hole_edges"] = sorted(open_loops, reverse=True)
        report["actions"].append(f"filled small holes ({len(open_loops)} hole(s) of at most "
                                 f"{max(open_loops)} edges)")
    if len(fixed) > 1:
        fixed = [_union(fixed)]
        report["united_components"] = len(kept)
        report["actions"].append(f"united {len(kept)} overlapping closed components")
    result = fixed[0]
    if not result.is_watertight:
        raise InputError(path, field, "a closed surface after repair", "open edges remain")
    report["output_faces"] = int(len(result.faces))
    report["output_volume_m3"] = float(result.volume)
    return result, report


def _boundary_loop_sizes(mesh: trimesh.Trimesh) -> list[int]:
    """Edge counts of the open boundary loops (edges used by one face only)."""
    edges = mesh.edges_sorted
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    open_edges = unique[counts == 1]
    if len(open_edges) == 0:
        return []
    import networkx as nx

    graph = nx.Graph()
    graph.add_edges_from(open_edges.tolist())
    return [g.number_of_edges() for g in (graph.subgraph(c) for c in nx.connected_components(graph))]


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Boolean union of closed meshes with manifold3d."""
    return trimesh.boolean.union(parts, engine="manifold")


def save_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Write a mesh (STL binary or PLY by suffix), in metres, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    mesh.export(str(tmp), file_type=path.suffix.lstrip(".").lower())
    os.replace(tmp, path)
    return path


def save_vtu_tetrahedra(path: str | os.PathLike, points_m: np.ndarray, tets: np.ndarray,
                        cell_data: dict | None = None, point_data: dict | None = None) -> Path:
    """A linear tetrahedral mesh as a VTK XML UnstructuredGrid (``.vtu``, ASCII; opens in ParaView),
    with per-cell and per-point arrays (scalars (n,) or vectors (n, 3)). Written to a temporary
    name and renamed."""
    path = Path(path)
    points_m, tets = np.asarray(points_m, float), np.asarray(tets, np.int64)

    def array(name, values):
        values = np.asarray(values, float)
        components = 1 if values.ndim == 1 else values.shape[1]
        body = " ".join(f"{v:.9g}" for v in values.reshape(-1))
        return (f'<DataArray type="Float64" Name="{name}" NumberOfComponents="{components}" format="ascii">'
                f"{body}</DataArray>")

    parts = ['<?xml version="1.0"?>', '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian">',
             "<UnstructuredGrid>", f'<Piece NumberOfPoints="{len(points_m)}" NumberOfCells="{len(tets)}">',
             "<Points>", array("Points", points_m), "</Points>", "<Cells>",
             '<DataArray type="Int64" Name="connectivity" format="ascii">'
             + " ".join(map(str, tets.reshape(-1))) + "</DataArray>",
             '<DataArray type="Int64" Name="offsets" format="ascii">'
             + " ".join(map(str, 4 * np.arange(1, len(tets) + 1))) + "</DataArray>",
             '<DataArray type="UInt8" Name="types" format="ascii">' + " ".join(["10"] * len(tets)) + "</DataArray>",
             "</Cells>"]
    if point_data:
        parts += ["<PointData>"] + [array(k, v) for k, v in point_data.items()] + ["</PointData>"]
    if cell_data:
        parts += ["<CellData>"] + [array(k, v) for k, v in cell_data.items()] + ["</CellData>"]
    parts += ["</Piece>", "</UnstructuredGrid>", "</VTKFile>"]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text("\n".join(parts) + "\n")
    os.replace(tmp, path)
    return path
