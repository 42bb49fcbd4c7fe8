"""The load-controlled simulation's helpers (kneeflow.predict.load_controlled)."""
import os
import subprocess
import sys

import numpy as np

from kneeflow.knee.equilibrium import KneeLoads
from kneeflow.predict.load_controlled import _interpolated

MUSCLES = ["vasmed_r", "vaslat_r", "vasint_r", "recfem_r", "semimem_r", "semiten_r", "bflh_r", "bfsh_r",
           "gasmed_r", "gaslat_r"]


def test_interpolated_loads_mix_key_by_key_in_a_fixed_order():
    """(1 - w) a + w b per key, a's keys first in a's order, then b's new ones: the order forces
    are summed in must not follow a set's (it changes with each process's string hashing)."""
    a = KneeLoads(muscle_tension_n={m: 10.0 * i for i, m in enumerate(MUSCLES[:8])},
                  generalized_n={"knee_add_r": 2.0}, tibia_force_n=np.array([0.0, -100.0, 0.0]))
    b = KneeLoads(muscle_tension_n={m: 100.0 for m in reversed(MUSCLES)}, gravity=False)
    mixed = _interpolated(a, b, 0.25)
    assert list(mixed.muscle_tension_n) == MUSCLES[:8] + ["gaslat_r", "gasmed_r"]    # b's new ones in b's order
    assert mixed.muscle_tension_n["vaslat_r"] == 0.75 * 10.0 + 0.25 * 100.0
    assert mixed.muscle_tension_n["gaslat_r"] == 0.25 * 100.0          # missing on a's side: 0
    assert mixed.generalized_n == {"knee_add_r": 0.75 * 2.0}
    np.testing.assert_allclose(mixed.tibia_force_n, [0.0, -75.0, 0.0])
    assert mixed.gravity is False                                      # the rest is b's


def test_interpolated_loads_do_not_depend_on_string_hashing():
    """The same mix in three interpreters with different hash seeds: the same keys in the same order."""
    code = ("from kneeflow.knee.equilibrium import KneeLoads; from kneeflow.predict.load_controlled import "
            f"_interpolated; a = KneeLoads(muscle_tension_n=dict.fromkeys({MUSCLES[:6]!r}, 1.0)); "
            f"b = KneeLoads(muscle_tension_n=dict.fromkeys({MUSCLES[3:]!r}, 2.0)); "
            "print(list(_interpolated(a, b, 0.5).muscle_tension_n))")
    orders = {subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONHASHSEED": seed},
                             capture_output=True, text=True, check=True).stdout for seed in ("1", "2", "3")}
    assert orders == {f"{MUSCLES}\n"}
