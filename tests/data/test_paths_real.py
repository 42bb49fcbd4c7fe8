"""Data-driven: muscle-tendon and ligament path lengths and moment arms of the OpenSim-JAM models.

At the default pose every DM / Lenhart muscle length is finite and plausible, and the wrapping
muscles are longer than their straight polylines. When the OpenSim 4.6 reference of
``benchmarks/opensim_reference.py`` is present (``benchmarks/results/opensim_<model>.npz``), a
subset of its poses is recomputed and compared with the project's limits: <= 0.5 mm RMS length
per muscle and <= 1 mm RMS moment arm per muscle-coordinate pair for central differences of the
length, and the default virtual-work moment arms (``method="opensim"``, OpenSim's
MomentArmSolver) to 1e-3 mm.
"""
import numpy as np
import pytest

from kneeflow.ms.kinematics import path_point_positions
from kneeflow.ms.osim import parse_osim
from kneeflow.ms.paths import ligament_lengths, moment_arms, muscle_tendon_lengths

pytestmark = pytest.mark.realdata

REPO = __import__("pathlib").Path(__file__).resolve().parents[2]
RESULTS = REPO / "benchmarks" / "results"
LENGTH_RMS_MM = 0.5
MOMENT_ARM_RMS_MM = 1.0
N_POSES = 12


@pytest.fixture(scope="module")
def models(dm_dir):
    out = {"dm": parse_osim(dm_dir / "DM.osim")}
    lenhart = dm_dir.parent / "lenhart2015" / "lenhart2015.osim"
    if lenhart.is_file():
        out["lenhart"] = parse_osim(lenhart)
    return out


def _straight(model, path):
    P, active = path_point_positions(model, path)
    P = P[active]
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def test_default_pose_lengths_finite_and_plausible(models):
    for key, m in models.items():
        L = muscle_tendon_lengths(m)
        assert L.shape == (len(m.muscles),) and np.isfinite(L).all(), key
        # 0.05-0.6 m, with room for the sartorius (0.607 m in DM at the default pose)
        assert L.min() > 0.05 and L.max() < 0.65, (key, L.min(), L.max())
        G = ligament_lengths(m)
        assert np.isfinite(G).all() and G.min() > 0.01 and G.max() < 0.7, key
        wrapped = {name for name, mu in m.muscles.items() if mu.path.wraps}
        longer = {name for i, (name, mu) in enumerate(m.muscles.items()) if L[i] > _straight(m, mu.path) + 1e-6}
        assert longer <= wrapped, key                      # only wrapping muscles get longer
        assert {"gaslat_r", "gasmed_r", "grac_r"} <= longer, key
        for i, (name, mu) in enumerate(m.muscles.items()):
            assert L[i] >= _straight(m, mu.path) - 1e-12, (key, name)


def _reference(key):
    path = RESULTS / f"opensim_{key}.npz"
    if not path.is_file():
        pytest.skip(f"OpenSim reference {path} not found: run benchmarks/opensim_reference.py "
                    "(OpenSim 4.6 environment) to compare with OpenSim")
    return np.load(path)


@pytest.mark.parametrize("key", ["dm", "lenhart"])
def test_lengths_and_moment_arms_match_opensim(models, key):
    if key not in models:
        pytest.skip(f"{key} model not found")
    m = models[key]
    ref = _reference(key)
    cn = [str(c) for c in ref["mtl_pose_coordinate_names"]]
    idx = np.linspace(0, ref["mtl_poses"].shape[0] - 1, N_POSES).astype(int)
    Q = ref["mtl_poses"][idx][:, [cn.index(c) for c in m.coordinate_names]]
    names = [str(n) for n in ref["muscle_names"]]
    L = muscle_tendon_lengths(m, Q, names)
    rms = np.sqrt(np.mean(((L - ref["mtl_lengths"][idx]) * 1e3) ** 2, axis=0))
    worst = int(np.argmax(rms))
    assert rms.max() <= LENGTH_RMS_MM, f"{names[worst]}: {rms.max():.3f} mm RMS"
    mc = [str(c) for c in ref["moment_arm_coordinate_names"]]
    mask_ref = ref["moment_arm_mask"].astype(bool)
    arms, mask = moment_arms(m, Q, names, mc, method="central")
    assert not (mask_ref & ~mask).any(), "pairs OpenSim finds non-zero that kneeflow's mask misses"
    e = (arms - ref["moment_arms"][idx]) * 1e3
    pair_rms = np.sqrt(np.mean(e ** 2, axis=0))[mask_ref]
    pairs = [f"{names[i]}:{mc[j]}" for i, j in np.argwhere(mask_ref)]
    assert pair_rms.max() <= MOMENT_ARM_RMS_MM, f"{pairs[int(np.argmax(pair_rms))]}: {pair_rms.max():.3f} mm"
    arms_os, _ = moment_arms(m, Q, names, mc, mask=mask)            # default: method="opensim"
    e_os = np.abs(arms_os - ref["moment_arms"][idx])[:, mask_ref] * 1e3
    assert e_os.max() < 1e-3
