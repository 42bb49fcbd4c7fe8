"""Reviewer figure of the segmentation: three orthogonal CT slices with the label outlines."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..figures import pyplot, save_png
from ..imaging.volume import Volume

#: Outline colours per label name (matplotlib colour names).
LABEL_COLOURS = {"femur": "tab:orange", "tibia": "tab:green", "patella": "tab:red", "fibula": "tab:purple",
                 "femoral_component": "tab:cyan", "tibial_tray": "tab:blue", "patellar_component": "tab:pink"}


def segmentation_overview(volume: Volume, labels: np.ndarray, names: dict[int, str], centre_m: np.ndarray,
                          path: str | os.PathLike, window_hu=(-200.0, 1600.0)) -> Path:
    """Write a PNG of the voxel-axis slices through ``centre_m`` (m) with each label's outline."""
    plt = pyplot()
    centre = np.clip(np.round(volume.world_to_index(np.asarray(centre_m)[None])[0]).astype(int), 0,
                     np.array(volume.shape) - 1)
    spacing_mm = volume.spacing_m * 1e3
    figure, axes = plt.subplots(1, 3, figsize=(15, 6))
    for axis, ax in enumerate(axes):
        index = [slice(None)] * 3
        index[axis] = int(centre[axis])
        image = np.asarray(volume.data[tuple(index)], dtype=float).T
        label_slice = labels[tuple(index)].T
        others = [a for a in range(3) if a != axis]
        extent = (0, image.shape[1] * spacing_mm[others[0]], 0, image.shape[0] * spacing_mm[others[1]])
        ax.imshow(image, cmap="gray", vmin=window_hu[0], vmax=window_hu[1], origin="lower", extent=extent)
        for value, name in sorted(names.items()):
            mask = label_slice == value
            if mask.any():
                ax.contour(mask.astype(float), levels=[0.5], colors=[LABEL_COLOURS.get(name, "yellow")],
                           linewidths=0.8, origin="lower", extent=extent)
        ax.set_title(f"voxel axis {'ijk'[axis]} = {centre[axis]}")
        ax.set_xlabel(f"{'ijk'[others[0]]} (mm)")
        ax.set_ylabel(f"{'ijk'[others[1]]} (mm)")
    handles = [plt.Line2D([], [], color=LABEL_COLOURS.get(n, "yellow"), label=n) for _, n in sorted(names.items())]
    figure.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    figure.tight_layout(rect=(0, 0.06, 1, 1))
    return save_png(figure, path, dpi=90)
