"""A PID region-tracking law written as a user would (tests of tuning a user law; importable as
``controller.law = "pid_law:LAW"`` with this directory on PYTHONPATH)."""
import jax.numpy as jnp

import jaxusv


def pid(params, ctx, t, eta, nu, z):
    """tau = -(kp e + kd nu + ki z), z_dot = e: e the body-frame error to the region centre."""
    d = eta - ctx.eta0(t, eta)
    c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
    psi_err = jnp.arctan2(jnp.sin(d[2]), jnp.cos(d[2]))
    e = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1], psi_err])
    tau = -(params["kp"] * e + params["kd"] * nu + params["ki"] * z)
    return jnp.clip(tau, -ctx.tau_max, ctx.tau_max), e


LAW = jaxusv.Law(name="pid", fn=pid,
                 params={"kp": jnp.array([4.0, 4.0, 2.0]), "kd": jnp.array([8.0, 8.0, 2.0]),
                         "ki": jnp.array([0.1, 0.1, 0.05])},
                 state=jnp.zeros(3))
