"""Ligament strands and bundles: the Blankevoort 1991 force law, vectorised over strands.

Law (Blankevoort & Huiskes 1991, J Biomech Eng 113:263; as OpenSim-JAM's
``Blankevoort1991Ligament``, Smith et al. 2016): strain e = (l - l0) / l0 with slack length l0,

* F = 0                       for e <= 0
* F = k e^2 / (2 e_t)         for 0 < e < e_t
* F = k (e - e_t / 2)         for e >= e_t

with k the linear stiffness (N per unit strain) and e_t the transition strain (0.06). The force is
continuous with a continuous slope at e_t. The slack length follows from a reference strain e_ref
at a reference pose with length l_ref: l0 = l_ref / (1 + e_ref).

Strands are grouped into bundles (``MCLs1 ... MCLs20`` -> ``MCLs``); calibration sets per-bundle
stiffness (shared by its strands in proportion to their default stiffness) and reference strain.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

#: Transition strain of the Blankevoort law (Blankevoort & Huiskes 1991).
TRANSITION_STRAIN = 0.06


def ligament_strain(length_m, slack_length_m):
    """Engineering strain (l - l0) / l0 (dimensionless), broadcast over arrays."""
    slack = np.asarray(slack_length_m, dtype=float)
    return (np.asarray(length_m, dtype=float) - slack) / slack


def ligament_force(length_m, slack_length_m, stiffness_n, transition_strain=TRANSITION_STRAIN):
    """Tension (N) of Blankevoort strands of length ``length_m`` (m), vectorised (broadcasting).

    ``stiffness_n`` is k in N per unit strain. Zero when slack (tension only).
    """
    e = ligament_strain(length_m, slack_length_m)
    k = np.asarray(stiffness_n, dtype=float)
    et = np.asarray(transition_strain, dtype=float)
    toe = k * e * e / (2.0 * et)
    linear = k * (e - 0.5 * et)
    return np.where(e <= 0.0, 0.0, np.where(e < et, toe, linear))


def ligament_force_derivative(length_m, slack_length_m, stiffness_n, transition_strain=TRANSITION_STRAIN):
    """dF/dl (N/m) of :func:`ligament_force` (for Newton Jacobians)."""
    e = ligament_strain(length_m, slack_length_m)
    slack = np.asarray(slack_length_m, dtype=float)
    k = np.asarray(stiffness_n, dtype=float)
    et = np.asarray(transition_strain, dtype=float)
    dfde = np.where(e <= 0.0, 0.0, np.where(e < et, k * e / et, k))
    return dfde / slack


def ligament_energy(length_m, slack_length_m, stiffness_n, transition_strain=TRANSITION_STRAIN):
    """Strain energy (J) stored in strands: the integral of :func:`ligament_force` over length."""
    e = ligament_strain(length_m, slack_length_m)
    slack = np.asarray(slack_length_m, dtype=float)
    k = np.asarray(stiffness_n, dtype=float)
    et = np.asarray(transition_strain, dtype=float)
    toe = k * e ** 3 / (6.0 * et)
    linear = k * et ** 2 / 6.0 + k * ((e ** 2 - et ** 2) / 2.0 - 0.5 * et * (e - et))
    return slack * np.where(e <= 0.0, 0.0, np.where(e < et, toe, linear))


#: strand reference strains of one bundle closer than this to their mean are one uniform value
#: (:meth:`StrandSet.with_bundle_properties`)
UNIFORM_STRAIN_TOLERANCE = 1e-12


def slack_length_from_reference_strain(reference_length_m, reference_strain):
    """l0 = l_ref / (1 + e_ref) (m): the slack length giving strain ``reference_strain`` at ``l_ref``."""
    return np.asarray(reference_length_m, dtype=float) / (1.0 + np.asarray(reference_strain, dtype=float))


def bundle_name(strand_name: str) -> str:
    """The bundle a strand belongs to: its name without the trailing strand number.

    ``MCLs12`` -> ``MCLs``, ``PT3`` -> ``PT``, ``ITB_r`` -> ``ITB_r``, ``pCAP1`` -> ``pCAP``.
    """
    match = re.fullmatch(r"(.*?[A-Za-z_])(\d+)", strand_name)
    return match.group(1) if match else strand_name


@dataclass
class StrandSet:
    """Ligament strands as arrays (one entry per strand), in a fixed order.

    ``stiffness_n`` in N per unit strain, lengths in m. ``bundle`` names the bundle of each strand.
    """

    names: list[str]
    bundle: list[str]
    stiffness_n: np.ndarray
    slack_length_m: np.ndarray
    transition_strain: np.ndarray

    def __post_init__(self):
        n = len(self.names)
        self.stiffness_n = np.asarray(self.stiffness_n, dtype=float).reshape(n)
        self.slack_length_m = np.asarray(self.slack_length_m, dtype=float).reshape(n)
        self.transition_strain = np.broadcast_to(np.asarray(self.transition_strain, float), (n,)).copy()
        if len(self.bundle) != n:
            raise ValueError("one bundle name per strand expected")
        if np.any(self.slack_length_m <= 0) or np.any(self.stiffness_n < 0):
            raise ValueError("slack lengths must be positive and stiffnesses non-negative")

    @property
    def bundles(self) -> dict[str, np.ndarray]:
        """Bundle name -> indices of its strands, in first-appearance order."""
        out: dict[str, list[int]] = {}
        for i, b in enumerate(self.bundle):
            out.setdefault(b, []).append(i)
        return {b: np.asarray(v) for b, v in out.items()}

    def forces(self, lengths_m: np.ndarray) -> np.ndarray:
        """Strand tensions (N), lengths (..., n_strands)."""
        return ligament_force(lengths_m, self.slack_length_m, self.stiffness_n, self.transition_strain)

    def strains(self, lengths_m: np.ndarray) -> np.ndarray:
        return ligament_strain(lengths_m, self.slack_length_m)

    def bundle_forces(self, lengths_m: np.ndarray) -> dict[str, np.ndarray]:
        """Bundle name -> summed tension (N) of its strands (scalar or per frame)."""
        f = self.forces(lengths_m)
        return {b: f[..., idx].sum(axis=-1) for b, idx in self.bundles.items()}

    def with_bundle_properties(self, reference_lengths_m: np.ndarray, stiffness_n: dict | None = None,
                               reference_strain: dict | None = None,
                               strain_pattern: np.ndarray | None = None) -> "StrandSet":
        """A copy with per-bundle total stiffness (N/strain, split over the strands in proportion to
        their current stiffness) and per-bundle reference strain at ``reference_lengths_m`` (m).

        A bundle's reference strain is the mean over its strands; each strand keeps its deviation
        from that mean in ``strain_pattern`` ((n_strands,) strains; default: the current strains at
        ``reference_lengths_m``), so a model whose strands of one bundle differ in reference strain
        (lenhart2015.osim's ACLpl: -0.12 to +0.03) keeps that recruitment pattern, shifted, and the
        bundle's nominal value reproduces the model exactly. Deviations below
        :data:`UNIFORM_STRAIN_TOLERANCE` count as zero (a uniform bundle stays exactly uniform).
        """
        k = self.stiffness_n.copy()
        l0 = self.slack_length_m.copy()
        groups = self.bundles
        for b, value in (stiffness_n or {}).items():
            idx = _bundle_indices(groups, b)
            share = self.stiffness_n[idx] / self.stiffness_n[idx].sum() if self.stiffness_n[idx].sum() > 0 \
                else np.full(idx.size, 1.0 / idx.size)
            k[idx] = float(value) * share
        reference_lengths_m = np.asarray(reference_lengths_m, dtype=float)
        pattern = self.strains(reference_lengths_m) if strain_pattern is None else np.asarray(strain_pattern, float)
        for b, value in (reference_strain or {}).items():
            idx = _bundle_indices(groups, b)
            deviation = pattern[idx] - pattern[idx].mean()
            deviation[np.abs(deviation) < UNIFORM_STRAIN_TOLERANCE] = 0.0
            l0[idx] = slack_length_from_reference_strain(reference_lengths_m[idx], value + deviation)
        return StrandSet(list(self.names), list(self.bundle), k, l0, self.transition_strain)

    def reference_strains(self, reference_lengths_m: np.ndarray) -> dict[str, float]:
        """Bundle name -> mean strand strain at the reference lengths."""
        e = self.strains(np.asarray(reference_lengths_m))
        return {b: float(e[idx].mean()) for b, idx in self.bundles.items()}


def _bundle_indices(groups: dict, bundle: str) -> np.ndarray:
    if bundle not in groups:
        raise KeyError(f"unknown ligament bundle {bundle!r}; bundles: {', '.join(groups)}")
    return groups[bundle]
