"""Every bad-input class ends in a ConfigError whose one-line message names the key."""
import math
import subprocess
import sys

import pytest

from jaxusv.config import ConfigError, load_config, parse_assignments
from jaxusv import cli


def err(raw):
    with pytest.raises(ConfigError) as e:
        load_config(raw)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_defaults_are_the_paper_preset():
    cfg = load_config(None)
    assert cfg.controller.kp == (2.0, 2.0, 400.0) and cfg.controller.beta == (10.0, 10.0, 1000.0)
    assert cfg.simulation.dt == 0.005 and cfg.region.yaw_bound == 0.08726646 == pytest.approx(math.pi / 36)
    assert cfg.controller.sigma[2] == 0.001745  # R8
    ks = cfg.controller.ks_resolved(cfg.region)  # R7
    assert ks[0] == pytest.approx(math.log(1.5) / 1.9) and ks[2] == pytest.approx(math.log(1.5) / (0.08726646 - 0.001745))
    assert cfg.vessel.params().Yvv == -36.2823


def test_unknown_key_and_section():
    assert "controller.gain" in err({"controller": {"gain": 1.0}})
    m = err({"controler": {"law": "rc"}})
    assert "[controler]" in m and "controller" in m


def test_wrong_type_and_choices():
    assert "simulation.t_final" in err({"simulation": {"t_final": "long"}})
    m = err({"controller": {"law": "pid"}})
    assert "controller.law" in m and "'nttc'" in m and "'rc'" in m
    assert "waves.enabled" in err({"waves": {"enabled": 1}})
    assert "simulation.record_every" in err({"simulation": {"record_every": 2.5}})


def test_wrong_length():
    m = err({"controller": {"beta": [1.0, 2.0]}})
    assert "controller.beta" in m and "3" in m
    assert "initial.theta_hat" in err({"initial": {"theta_hat": [0.0] * 7}})


def test_nan_and_inf():
    assert "controller.eps" in err({"controller": {"eps": float("nan")}})
    assert "controller.kp[1]" in err({"controller": {"kp": [2.0, float("inf"), 400.0]}})


def test_infeasible_sigma_omega_ks():
    m = err({"controller": {"sigma": [0.1, 0.1, 0.1]}})  # the paper's printed sigma_3 = 0.1 > R_yaw (R8)
    assert "controller.sigma[2]" in m and "region.yaw_bound" in m
    assert "controller.sigma[0]" in err({"controller": {"sigma": [2.0, 0.1, 0.001]}})
    assert "controller.omega[1]" in err({"controller": {"omega": [0.5, 1.5, 0.5]}})
    m = err({"controller": {"ks": [0.1, 0.3, 8.0]}})
    assert "controller.ks[0]" in m and "0.2134" in m
    load_config({"controller": {"ks": [0.3, 0.3, 8.0]}})  # larger than the bound is fine


def test_nonpositive_dt_and_t_final():
    assert "simulation.dt" in err({"simulation": {"dt": 0.0}})
    assert "simulation.t_final" in err({"simulation": {"t_final": -1.0}})
    assert "simulation.dt" in err({"simulation": {"t_final": 1.0, "dt": 0.003}})  # not a whole number of steps


def test_unstable_dt_names_the_largest_stable_dt():
    m = err({"simulation": {"dt": 0.008, "t_final": 0.8}})
    assert "simulation.dt" in m and "largest stable dt = 0.0076728" in m
    m = err({"controller": {"beta": [10.0, 10.0, 2000.0]}})
    assert "simulation.dt" in m and "0.0038364" in m


def test_sampled_period_checks():
    m = err({"controller": {"sampling": "sampled", "period": 0.0075}})
    assert "controller.period" in m and "whole number" in m
    m = err({"controller": {"sampling": "sampled", "period": 0.01}})
    assert "controller.period" in m and "largest stable period" in m
    load_config({"controller": {"sampling": "sampled", "period": 0.005}})


def test_actuator_lag_checks():
    assert "actuator.time_constant[1]" in err({"actuator": {"time_constant": [0.1, 0.001, 0.0]}})
    assert "actuator.time_constant[0]" in err({"actuator": {"time_constant": [-0.1, 0.0, 0.0]}})


def test_vessel_coefficients_override_by_name():
    cfg = load_config({"vessel": {"preset": "skjetne2004", "Yvv": -36.0}})
    p = cfg.vessel.params()
    assert p.Yvv == -36.0 and p.Yr == -7.25
    assert "vessel.Yzz" in err({"vessel": {"Yzz": 1.0}})
    assert "vessel.preset" in err({"vessel": {"preset": "titanic"}})


def test_theta_hat_true_option():
    cfg = load_config({"initial": {"theta_hat": "true"}})
    assert cfg.initial.theta_hat == "true"
    assert "initial.theta_hat" in err({"initial": {"theta_hat": "false"}})


def test_set_assignments_and_updated():
    ch = parse_assignments(["controller.law=rc", "controller.beta=[1, 2, 300]", "waves.enabled=true"])
    assert ch == {"controller.law": "rc", "controller.beta": [1, 2, 300], "waves.enabled": True}
    cfg = load_config(None, ch)
    assert cfg.controller.law == "rc" and cfg.controller.beta == (1.0, 2.0, 300.0)
    with pytest.raises(ConfigError, match="section.key=value"):
        parse_assignments(["law=rc"])
    assert "controller.lawz" in str(pytest.raises(ConfigError, cfg.updated, {"controller.lawz": 1}).value)


def test_resolved_config_round_trips():
    cfg = load_config({"controller": {"law": "rc"}, "vessel": {"Yvv": -30.0}})
    again = load_config(cfg.to_dict())
    assert again.controller == cfg.controller.__class__(**{**cfg.controller.__dict__, "ks": again.controller.ks})
    assert again.vessel.params() == cfg.vessel.params()


def test_missing_and_invalid_file(tmp_path):
    assert "no such config file" in err(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[simulation\nt_final = 1")
    assert "invalid TOML" in err(bad)


def test_cli_error_is_one_line_without_traceback(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[controller]\nkp = [1.0, 2.0]\n")
    rc = cli.main(["simulate", str(cfg), "--out", str(tmp_path / "o")])
    err_text = capsys.readouterr().err
    assert rc == 2 and err_text.count("\n") == 1 and "controller.kp" in err_text and "Traceback" not in err_text
    rc = cli.main(["simulate", str(cfg), "--out", str(tmp_path / "o"), "--set", "controller.kp=[1, 2, 3]",
                   "--set", "simulation.dt=-1"])
    assert rc == 2 and "simulation.dt" in capsys.readouterr().err


def test_python_m_entry_point_reports_errors(tmp_path):
    p = subprocess.run([sys.executable, "-m", "jaxusv", "simulate", "missing.toml", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "missing.toml" in p.stderr and "Traceback" not in p.stderr


def test_a_user_law_and_its_params_are_config_keys():
    """controller.law names a built-in law or "module:attribute"; [controller.params] holds numbers
    or lists of numbers by name (checked against the law where it is resolved, jaxusv.laws), kept
    in the resolved config; the integrator is resolved once into an object."""
    from jaxusv.sim.integrators import RK4, Adaptive

    cfg = load_config({"controller": {"law": "my_pkg.laws:PID", "params": {"kd": [6.0, 6.0, 2.0], "ki": 0.1}}})
    assert cfg.controller.law == "my_pkg.laws:PID" and cfg.controller.params == {"kd": [6.0, 6.0, 2.0], "ki": 0.1}
    assert load_config(cfg.to_dict()).controller.params == cfg.controller.params  # round trip
    assert "params" not in load_config(None).to_dict()["controller"]
    assert "controller.params.kd[1]" in err({"controller": {"law": "m:L", "params": {"kd": [1.0, "x"]}}})
    assert "controller.params" in err({"controller": {"law": "m:L", "params": 3}})
    m = err({"controller": {"law": "not a spec"}})
    assert m.startswith("controller.law:") and "module:attribute" in m
    assert load_config(None).integrator() == Adaptive()  # "auto" in continuous mode without a lag
    assert load_config(None, {"simulation.integrator": "rk4"}).integrator() == RK4()
    assert load_config(None, {"simulation.rtol": 1e-8}).integrator() == Adaptive(rtol=1e-8)
