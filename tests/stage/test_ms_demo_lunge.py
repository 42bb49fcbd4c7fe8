"""The demo lunge through the musculoskeletal stage: plausible muscle mechanics and knee contact.

The demo subject (78 kg, 1.80 m, as in config/subjects.tsv) performs a stationary lunge to 60 deg of
right-knee flexion with both feet on force plates (kneeflow.demo.trials; 90 deg until the demo knee's
patellofemoral limit moved it, see LUNGE). With ground reactions that are consistent with the
motion, static optimisation of the generic model needs no muscle at its activation bound and almost
no reserve, the pelvis residuals stay small, and the tibiofemoral contact force peaks within the
range of static-optimisation estimates of generic models (in vivo, instrumented implants: about
2.5-4 body weights for lunges and deep knee bends to ~90 deg and 2.2-2.5 for sit-to-stand, Kutzner
et al. 2010; here 2.0-5 for the shallower lunge: measured 2.38). The former single-leg trial failed all of these: a muscle at its bound in all
301 frames, 6 N m RMS of ankle reserve, 7 N m RMS of pelvis-tilt residual and an 8.9 BW peak.

The medial-lateral split (+-20 mm, Winby et al. 2009) may lift the lateral compartment off only
briefly where the knee is lightly loaded: around 1 s, as the lunge starts down, the total falls to
0.6 BW and the lateral share to -0.11 BW for 10 frames (measured). Before the passive fibre curves
were fitted to measured passive moments (benchmarks/passive_moments.py) the passive vasti and
gluteals (2.3 kN at 90 deg of knee flexion) kept the knee compressed throughout.
"""
import json

import numpy as np
import pandas as pd
import pytest

from kneeflow.demo.trials import generate_demo_trials
from kneeflow.ms.generic_model import write_osim
from kneeflow.ms.stage import run_ms

MASS_KG, HEIGHT_M = 78.0, 1.80


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo_lunge")
    trials = root / "trials"
    generate_demo_trials(trials, seed=0, mass_kg=MASS_KG, height_m=HEIGHT_M)
    return root, trials, write_osim(None, root / "generic_lower_limb.osim")


@pytest.fixture(scope="module")
def lunge(demo):
    root, trials, model = demo
    out = root / "ms"
    run_ms(model, trials / "lunge.trc", out, grf_path=trials / "lunge_grf.mot",
           external_loads_path=trials / "lunge_external_loads.xml", static_path=trials / "static.trc",
           mass_kg=MASS_KG, config_section={"marker_cutoff_hz": 6.0, "coordinate_cutoff_hz": 6.0})
    return out, json.loads((out / "qc.json").read_text())


def test_no_muscle_pinned_at_its_bound_and_small_reserves(lunge):
    out, qc = lunge
    assert qc["frames_failed"] == []
    assert len(qc["frames_at_bound"]) <= 3, qc["frames_at_bound"][:20]
    activations = pd.read_csv(out / "activations.csv").drop(columns="time_s")
    assert (activations.to_numpy() > 0.999).sum(axis=0).max() <= 3
    dynamics = pd.read_csv(out / "id.csv")
    for coordinate, rms in qc["reserve_use_rms"].items():
        column = next(c for c in dynamics.columns if c.startswith(coordinate + "_"))
        peak = float(np.abs(dynamics[column]).max())
        assert rms <= max(0.05 * peak, 0.25), (coordinate, rms, peak)


def test_passive_muscle_moments_of_the_measured_size(lunge):
    """qc.json compares the trial's passive muscle moments with Riener & Edrich (1999) at the same
    angles; with Rajagopal's passive curves the knee's was about 20 times the measured one."""
    _, qc = lunge
    passive = qc["passive_muscle_moments"]
    assert set(passive) == {"reference", "hip_flex_r", "knee_flex_r", "ankle_flex_r", "hip_flex_l", "knee_flex_l",
                            "ankle_flex_l"}
    for name in ("hip_flex_r", "knee_flex_r", "ankle_flex_r", "knee_flex_l", "ankle_flex_l"):
        assert passive[name]["difference_rms_Nm"] < 5.0, (name, passive[name])
        assert passive[name]["riener_edrich_rms_Nm"] > 0.5
    # the rear hip extends to 21 deg, where the measured flexing moment (19 N m RMS) includes the
    # hip capsule's and ligaments', which the model lacks: its muscles' share is smaller
    rear_hip = passive["hip_flex_l"]
    assert 0.5 < rear_hip["model_rms_Nm"] < rear_hip["riener_edrich_rms_Nm"]


def test_pelvis_residuals_small(lunge):
    _, qc = lunge
    for name, summary in qc["pelvis_residuals"].items():
        limit = 5.0 if summary["unit"] == "N" else 2.0            # N (about 0.7 % BW) / N m
        assert summary["rms"] < limit, (name, summary)


def test_tibiofemoral_contact_in_a_physiological_range(lunge):
    out, qc = lunge
    tf = qc["tibiofemoral_reaction"]
    assert 2.0 <= tf["peak_total_body_weights"] <= 5.0, tf
    reactions = pd.read_csv(out / "joint_reactions.csv")
    medial, lateral = reactions["tf_medial_N"], reactions["tf_lateral_N"]
    body_weight = MASS_KG * 9.80665
    liftoff = (medial < 0) | (lateral < 0)
    assert tf["frames_with_liftoff"] == int(liftoff.sum()) <= 15
    assert (reactions["tf_total_N"][liftoff] < 1.0 * body_weight).all()
    assert min(medial.min(), lateral.min()) > -0.15 * body_weight
    share = medial / (medial + lateral)
    # medial share over the trial 55-75 % (in vivo ~55-70 %); at the peak the generic model's
    # laterally inclined patellar tendon (coupled tibial rotation) moves load to the lateral side
    assert 0.55 <= share.mean() <= 0.75, share.describe()
    assert share[reactions["tf_total_N"].idxmax()] > 0.4
    ik = pd.read_csv(out / "ik.csv")
    knee = np.degrees(ik[next(c for c in ik.columns if c.startswith("knee_flex_r_"))])
    from kneeflow.demo.trials import LUNGE
    assert abs(knee.max() - LUNGE["knee_flex_r_deg"]) <= 3.0          # IK recovers the lunge's depth


def test_seated_trial_without_a_seat_is_flagged(demo, caplog):
    """The seated knee extension has no seat in its loads: the pelvis residual carries the body
    weight, and the stage says so (log and qc.json); the lunge, with both feet on plates, does not."""
    root, trials, model = demo
    out = root / "ms_seated"
    with caplog.at_level("WARNING", logger="kneeflow.ms"):
        run_ms(model, trials / "knee_extension.trc", out, static_path=trials / "static.trc", mass_kg=MASS_KG,
                    config_section={"marker_cutoff_hz": 6.0, "coordinate_cutoff_hz": 6.0})
    saved = json.loads((out / "qc.json").read_text())
    assert len(saved["warnings"]) == 1 and "external support" in saved["warnings"][0]
    assert "(100% of body weight)" in saved["warnings"][0], saved["warnings"]
    assert any("external support" in r.getMessage() for r in caplog.records)


def test_lunge_has_no_unsupported_weight_warning(lunge):
    _, qc = lunge
    assert "warnings" not in qc
