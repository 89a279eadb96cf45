"""float32 against float64 on the paper scenarios.

What we state (and check): on the Table 2 wave scenario (200 s) float32 stays
within 0.1 m / 0.05 rad of float64 at every recorded sample and within 2 % on
every RMS input; on the calm scenario through the t = 200 s switch (250 s) within
1 m and 5 %.  The departure is not float32's resolution (1e-7) but rounding
amplified by the saturated, switching law; the in-region fractions are
ill-conditioned (the ship sits on the boundary) and are not compared.
"""
import numpy as np
import pytest

import jaxusv

RK4 = {"simulation.integrator": "rk4"}  # the statement is about fixed 5 ms steps (the default is adaptive)
CASES = [
    ("paper_waves.toml", {**RK4, "controller.law": "nttc"}, 0.1, 0.05, 0.02),
    ("paper_waves.toml", {**RK4, "controller.law": "rc"}, 0.1, 0.05, 0.02),
    ("paper_calm.toml", {**RK4, "simulation.t_final": 250.0, "controller.law": "nttc"}, 1.0, 0.1, 0.05),
]


@pytest.mark.parametrize("sweep,changes,pos_tol,yaw_tol,rms_rel", CASES)
def test_float32_departure_is_bounded(sweep, changes, pos_tol, yaw_tol, rms_rel):
    from conftest import SWEEPS

    path = f"{SWEEPS}/{sweep}"
    r64 = jaxusv.simulate(path, changes=changes)
    r32 = jaxusv.simulate(path, changes={**changes, "simulation.precision": "float32"})
    assert r32.record["eta"].dtype == np.float32 and r64.record["eta"].dtype == np.float64
    de = np.abs(r64.record["eta"][0] - r32.record["eta"][0])
    de[:, 2] = np.abs(np.angle(np.exp(1j * (r64.record["eta"][0, :, 2] - r32.record["eta"][0, :, 2]))))
    rel = np.abs(r32.metrics["rms_tau"][0] / r64.metrics["rms_tau"][0] - 1)
    print(f"{sweep} {changes}: max |d pos| = {de[:, :2].max():.3g} m, max |d psi| = {de[:, 2].max():.3g} rad, "
          f"rms rel = {rel.max():.3g}")
    assert de[:, :2].max() < pos_tol and de[:, 2].max() < yaw_tol and rel.max() < rms_rel
