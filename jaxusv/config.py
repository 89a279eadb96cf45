"""TOML configuration: parsed and validated once, at the edge, into frozen dataclasses
(docs/MODEL.md §9).  Every key has the ``paper`` preset's default; an unknown key, a wrong
type or length, a non-finite number or an infeasible value raises
:class:`ConfigError` naming the key and what is allowed.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Union

from . import examples
from .model import stability
from .model import vessel as vs
from .sim import integrators
from .validate import INT32_MAX, ConfigError, check_count, check_number, check_value, key_name, plain, show  # noqa: F401 (re-exported)

PI = math.pi


def _vec(n, default=None, **meta):
    return field(default=tuple(default) if default is not None else None, metadata={"len": n, **meta})


def _opt(default, **meta):
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Simulation:
    t_final: float = _opt(200.0, positive=True, help="duration of the run, s; a whole number of dt")
    dt: float = _opt(0.005, positive=True, help="RK4 step, s, or the wave-hold grid that adaptive substeps never cross; refused where RK4 is unstable, max beta_i/m_ii * dt >= 2.78")  # R12
    record_every: int = _opt(100, positive=True, maximum=INT32_MAX, help="steps between recorded samples; must divide t_final / dt, so every sample lies on its labelled time")
    precision: str = _opt("float64", choices=("float64", "float32"), help="floating-point precision of every leaf; float64 needs JAX's 64-bit mode")
    seed: int = _opt(0, nonnegative=True, maximum=2**63 - 1, help="wave-noise seed; trajectory i uses fold_in(key(seed), i)")  # jax.random.key takes int64
    divergence_bound: float = _opt(100.0, positive=True, help="|nu_i| above this (m/s, rad/s), or a non-finite state, counts as diverged")
    # R15: "adaptive" = error-controlled embedded pair (continuous mode), dt only places the
    # wave-hold breakpoints; "rk4" = fixed steps of dt; "auto" = adaptive in continuous mode
    # without an actuator lag (its fast saturation-bounded mode), RK4 in sampled and lag modes
    # (physical modes that fixed steps resolve).  Sampled mode always steps RK4 at dt.
    integrator: str = _opt("auto", choices=("auto", "adaptive", "rk4"), help="\"adaptive\": error-controlled embedded pair; \"rk4\": fixed steps of dt; \"auto\": adaptive for the continuous law without lag, else RK4")
    pair: str = _opt("dopri5", choices=("dopri5", "bosh3"), help="embedded pair of the adaptive integrator: Dormand-Prince 5(4) or Bogacki-Shampine 3(2)")
    rtol: float = _opt(1e-10, positive=True, help="relative tolerance of the adaptive integrator; float32 needs >= 1e-6")  # 1e-10: RMS tau within 0.04 % of the limits (Table 2, seed 0)
    atol: float = _opt(1e-10, positive=True, help="absolute tolerance of the adaptive integrator; float32 needs >= 1e-6")
    max_substeps: int = _opt(100_000, positive=True, maximum=INT32_MAX, help="adaptive attempts per hold interval; an interval that runs out is reported \"not converged\"")  # adaptive attempts per hold interval (int32 counter)


@dataclass(frozen=True)
class Vessel:
    preset: str = _opt("paper", choices=tuple(vs.PRESETS), help="\"paper\": Table 1 plus the adaptive entries of Skjetne et al. 2004; \"skjetne2004\": that paper's values")
    overrides: Mapping[str, float] = field(default_factory=dict, metadata={"help": "any model coefficient, overriding the preset (Xuu is X_|u|u, Yrv is Y_|r|v, ...)"})

    def params(self) -> vs.VesselParams:
        return vs.preset(self.preset, **self.overrides)


@dataclass(frozen=True)
class Initial:
    eta: tuple = _vec(3, (-10.0, -10.0, 0.0), help="initial pose [x, y, psi]: m, m, rad")
    nu: tuple = _vec(3, (0.0, 0.0, 0.0), help="initial velocity [u, v, r]: m/s, m/s, rad/s")
    theta_hat: Union[tuple, str] = _vec(8, (0.0,) * 8, choices=("true",), help="initial estimate of the 8 unknown parameters; \"true\" starts from the true values")  # R9


@dataclass(frozen=True)
class Trajectory:
    kind: str = _opt("paper", choices=("paper", "line"), help="region-centre path: \"paper\" (line, then a sinusoid after t_switch) or \"line\"")
    speed: float = _opt(0.4, help="x0 = speed * t, m/s")
    amplitude: float = _opt(100.0, help="y0 = amplitude * sin(frequency * (t - phase_time)) on the curve, m")
    frequency: float = _opt(0.01, help="angular frequency of the sinusoid, rad/s")
    phase_time: float = _opt(80.0, help="phase of the sinusoid, s: 80 as printed (y0 jumps 93 m at t = 200 s); 200 is continuous")  # R3
    t_switch: float = _opt(200.0, help="time the line turns into the sinusoid, s")
    curve_yaw: str = _opt("tangent", choices=("tangent", "printed"), help="heading on the curve: \"tangent\" = atan2(dy0/dt, dx0/dt); \"printed\" = w K_r cos(w (t - 80))")  # R4


@dataclass(frozen=True)
class Region:
    radius: float = _opt(2.0, positive=True, help="position bound R_p of the region, m")
    yaw_bound: float = _opt(0.08726646, positive=True, help="yaw bound R_yaw of the region, rad (pi/36 as printed)")  # pi/36 as printed in docs/MODEL.md §9
    scaling: tuple = _vec(3, (1.0, 1.0, 1.0), positive=True, help="constant diagonal of the scaling matrix L")

    def bounds(self):
        return (self.radius, self.radius, self.yaw_bound)


#: The built-in control laws; ``controller.law`` may also name a ``jaxusv.Law`` as "module:attribute".
BUILTIN_LAWS = ("nttc", "rc")
_LAW_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def is_law_spec(text: str) -> bool:
    """Whether ``text`` has the form "module:attribute" of a user law."""
    return isinstance(text, str) and bool(_LAW_SPEC.match(text))


@dataclass(frozen=True)
class Controller:
    law: str = _opt("nttc", help="\"nttc\": adaptive non-strict tracking; \"rc\": region control, NTTC without the switching term; or \"module:attribute\" naming a jaxusv.Law importable from the current directory or PYTHONPATH")
    kp: tuple = _vec(3, (2.0, 2.0, 400.0), positive=True, help="position and yaw gains k_p")
    eps: float = _opt(5.0, positive=True, help="gain epsilon of the region term in the reference velocity")
    beta: tuple = _vec(3, (10.0, 10.0, 1000.0), positive=True, help="diagonal of beta_v, the velocity-error gain")
    gamma: tuple = _vec(8, (7.5e-9, 2e-8, 4e-9, 1.5e-7, 1e-8, 1.5e-8, 1e-8, 1.5e-7), nonnegative=True, help="diagonal of the adaptation gain Gamma")
    omega: tuple = _vec(3, (0.5, 0.5, 0.5), help="switching-term weights omega, each in [0, 1]")
    sigma: tuple = _vec(3, (0.1, 0.1, 0.001745), help="switching-term margins sigma, 0 < sigma_i < R_i; sigma_3 is read as 0.1 degree")  # R8: sigma_3 read as 0.1 degree
    ks: Optional[tuple] = _vec(3, None, help="switching gains K_s; unset: the bound ln(1+omega)/(R-sigma) of Eq. 18; smaller values are refused")  # R7: default ln(1+omega)/(R-sigma)
    tau_max: tuple = _vec(3, (20.0, 15.0, 15.0), positive=True, help="input saturation: N, N, N m")
    sampling: str = _opt("continuous", choices=("continuous", "sampled"), help="\"continuous\": law evaluated at every stage; \"sampled\": every period, held (max beta_i/m_ii * period < 2)")  # R13
    period: float = _opt(0.005, positive=True, help="sample period of the sampled law, s; a whole number of dt")
    # [controller.params]: a user law's params by name (checked against the law's defaults by jaxusv.laws)
    params: Mapping[str, Any] = field(default_factory=dict, metadata={"type": "table", "help": "a table overriding the law's params by name; each value must have the shape of the law's default"})

    def ks_bound(self, region: Region) -> tuple:
        return tuple(math.log1p(o) / (R - s) for o, s, R in zip(self.omega, self.sigma, region.bounds()))

    def ks_resolved(self, region: Region) -> tuple:
        return self.ks if self.ks is not None else self.ks_bound(region)


@dataclass(frozen=True)
class Actuator:
    time_constant: tuple = _vec(3, (0.0, 0.0, 0.0), nonnegative=True, help="first-order thruster lag T per axis, s; 0 = none; refused if dt/T >= 2.78")  # R14


@dataclass(frozen=True)
class Waves:
    enabled: bool = _opt(False, help="second-order wave force per DOF, body frame, exactly discretised, one key per trajectory")
    sigma: float = _opt(0.5, nonnegative=True, help="gain sigma of h(s) = K_w s / (s^2 + 2 lambda omega0 s + omega0^2), K_w = 2 lambda omega0 sigma")
    lambda_: float = _opt(0.1, positive=True, key="lambda", help="damping ratio lambda of the wave filter")
    omega0: float = _opt(0.8, positive=True, help="peak frequency omega0 of the wave filter, rad/s")
    intensity: float = _opt(1.0, nonnegative=True, help="white-noise intensity q; the stationary output variance is q lambda omega0 sigma^2")  # R11


SECTIONS: dict[str, type] = {
    "simulation": Simulation, "vessel": Vessel, "initial": Initial, "trajectory": Trajectory,
    "region": Region, "controller": Controller, "actuator": Actuator, "waves": Waves,
}
#: Sections a config file may hold that an application package owns: ``[montecarlo]``
#: (:mod:`jaxusv.montecarlo`) and ``[tuning]`` (:mod:`jaxusv.tuning`).  This module imports
#: neither: the owner hands its section class with ``sections=`` (name -> dataclass), and the
#: table is parsed and checked with the rest of the config.  A config loaded without that class
#: keeps the table unparsed (:attr:`Config.pending`); the owner parses and checks it with
#: :meth:`Config.with_sections` before it uses it (``jaxusv.montecarlo.run``,
#: ``jaxusv.tuning.run``), and the command line hands every section at load.
APPLICATION_SECTIONS = ("montecarlo", "tuning")


def parse_section(name: str, cls: type, raw: Any):
    """Validate one section's table into its dataclass (no cross-field checks)."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"[{name}]: expected a table, got {show(raw)}", key=f"[{name}]")
    if hasattr(cls, "from_table"):  # sections with their own layout (e.g. [tuning]: free and bounds)
        return cls.from_table(name, raw)
    hints = typing.get_type_hints(cls)
    fields = {key_name(f): f for f in dataclasses.fields(cls) if f.name not in ("overrides", "params")}
    values, overrides = {}, {}
    for key, value in raw.items():
        where = f"{name}.{key}"
        if key in fields:
            f = fields[key]
            if "parse" in f.metadata:  # a structured value (e.g. montecarlo.spread): the field's own parser
                values[f.name] = f.metadata["parse"](where, value)
                continue
            hint = hints[f.name]
            if typing.get_origin(hint) is Union:
                hint = next(a for a in typing.get_args(hint) if a is not type(None))
                if typing.get_origin(hint) is Union:
                    hint = tuple
            values[f.name] = check_value(where, value, f, hint)
        elif cls is Vessel and key in vs.COEFFICIENTS:
            overrides[key] = check_number(where, value, float, {})
        elif cls is Controller and key == "params":
            values["params"] = _law_params(where, value)
        else:
            allowed = list(fields) + (list(vs.COEFFICIENTS) if cls is Vessel else []) + (["params"] if cls is Controller else [])
            raise ConfigError(f"{where}: unknown key; allowed keys in [{name}]: {', '.join(allowed)}", key=where)
    if cls is Vessel:
        values["overrides"] = overrides
    return cls(**values)


def _law_params(where: str, table) -> dict:
    """[controller.params]: name -> a number or a (nested) list of numbers; shapes are checked
    against the law's defaults where the law is resolved (jaxusv.laws)."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table of the law's params by name, got {show(table)}", key=where)

    def number_tree(at, v):
        if isinstance(v, list):
            return [number_tree(f"{at}[{i}]", x) for i, x in enumerate(v)]
        return check_number(at, v, float, {})
    return {k: number_tree(f"{where}.{k}", v) for k, v in table.items()}


@dataclass(frozen=True)
class Config:
    simulation: Simulation = field(default_factory=Simulation)
    vessel: Vessel = field(default_factory=Vessel)
    initial: Initial = field(default_factory=Initial)
    trajectory: Trajectory = field(default_factory=Trajectory)
    region: Region = field(default_factory=Region)
    controller: Controller = field(default_factory=Controller)
    actuator: Actuator = field(default_factory=Actuator)
    waves: Waves = field(default_factory=Waves)
    extra: Mapping[str, Any] = field(default_factory=dict)  # the parsed application sections, e.g. [montecarlo]
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)
    #: the section classes handed to :meth:`from_dict` (name -> dataclass), kept for :meth:`updated`
    sections: Optional[Mapping[str, type]] = field(default=None, compare=False, repr=False)

    # -- construction -----------------------------------------------------------
    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], sections: Optional[Mapping[str, type]] = None) -> "Config":
        """Validate ``raw`` (section name -> table).  ``sections`` (name -> dataclass) are the
        sections other packages own, parsed into :attr:`extra`; a table of
        :data:`APPLICATION_SECTIONS` whose class is not handed stays unparsed (:attr:`pending`).
        Any other section name is refused."""
        if not isinstance(raw, Mapping):
            raise ConfigError("config: expected a table of sections", key="config")
        sections = sections or {}
        parsed, extra = {}, {}
        for name, table in raw.items():
            if name in SECTIONS:
                parsed[name] = parse_section(name, SECTIONS[name], table)
            elif name in sections:
                extra[name] = parse_section(name, sections[name], table)
            elif name in APPLICATION_SECTIONS:
                if not isinstance(table, Mapping):
                    raise ConfigError(f"[{name}]: expected a table, got {show(table)}", key=f"[{name}]")
            else:
                known = list(SECTIONS) + list(sections) + [n for n in APPLICATION_SECTIONS if n not in sections]
                raise ConfigError(f"[{name}]: unknown section; allowed sections: {', '.join(known)}", key=f"[{name}]")
        cfg = cls(**parsed, extra=extra, raw=copy.deepcopy(dict(raw)), sections=dict(sections) or None)
        cfg.check()
        return cfg

    def updated(self, changes: Mapping[str, Any]) -> "Config":
        """A new, re-validated Config with ``{"section.key": value}`` changes applied."""
        return Config.from_dict(apply_changes(self.raw, plain(dict(changes or {}))), self.sections)

    @property
    def pending(self) -> tuple:
        """The names of the application sections this config holds unparsed (no class was handed)."""
        return tuple(name for name in self.raw if name in APPLICATION_SECTIONS and name not in self.extra)

    def with_sections(self, sections: Mapping[str, type]) -> "Config":
        """This config with its pending tables of ``sections`` (name -> dataclass) parsed and the
        whole config checked again; itself when none of them is pending."""
        todo = {name: cls for name, cls in sections.items() if name in self.pending}
        if not todo:
            return self
        extra = {**self.extra, **{name: parse_section(name, cls, self.raw[name]) for name, cls in todo.items()}}
        cfg = dataclasses.replace(self, extra=extra, sections={**(self.sections or {}), **todo})
        cfg.check()
        return cfg

    # -- cross-field feasibility -----------------------------------------------
    def check(self) -> None:
        sim, ctl, reg = self.simulation, self.controller, self.region
        if ctl.law not in BUILTIN_LAWS and not is_law_spec(ctl.law):
            raise ConfigError(f"controller.law: got {show(ctl.law)}; allowed: {', '.join(map(repr, BUILTIN_LAWS))}, "
                              f'or "module:attribute" naming a jaxusv.Law', key="controller.law")
        if ctl.params and ctl.law in BUILTIN_LAWS:
            raise ConfigError(f"controller.params: the built-in law {ctl.law!r} takes its gains from the [controller] "
                              f"keys ({', '.join(k for k in ('kp', 'eps', 'beta', 'gamma', 'omega', 'sigma', 'ks'))})",
                              key="controller.params")
        for sec in self.extra.values():
            if hasattr(sec, "check"):
                sec.check(self)
        steps = sim.t_final / sim.dt
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ConfigError(f"simulation.t_final: {sim.t_final:g} s must be a whole number of simulation.dt = "
                              f"{sim.dt:g} s steps (t_final / dt = {steps:.6g})", key="simulation.t_final")
        n_steps = check_count("simulation.t_final", int(round(steps)), what="the step counter t_final / dt")
        if sim.record_every > n_steps or n_steps % sim.record_every:
            start = min(sim.record_every, n_steps)
            near = next((d for d in range(start, max(start - 10**5, 0), -1) if n_steps % d == 0), 1)
            raise ConfigError(
                f"simulation.record_every: {sim.record_every} must divide the {n_steps} steps of t_final / dt, so "
                f"that every sample lies on its labelled time (e.g. {near})", key="simulation.record_every")
        for i, (o, s, R) in enumerate(zip(ctl.omega, ctl.sigma, reg.bounds())):
            if not 0.0 <= o <= 1.0:
                raise ConfigError(f"controller.omega[{i}]: must lie in [0, 1], got {o!r}", key=f"controller.omega[{i}]")
            if not 0.0 < s < R:
                bound = "region.radius" if i < 2 else "region.yaw_bound"
                raise ConfigError(f"controller.sigma[{i}]: must satisfy 0 < sigma < R = {R:.6g} ({bound}), got {s!r}", key=f"controller.sigma[{i}]")
        if ctl.ks is not None:
            for i, (k, kb) in enumerate(zip(ctl.ks, ctl.ks_bound(reg))):
                if k < kb * (1 - 1e-9):
                    raise ConfigError(f"controller.ks[{i}]: must be >= ln(1+omega)/(R-sigma) = {kb:.6g}, got {k!r}", key=f"controller.ks[{i}]")
        m_ii = stability.inertias(self.vessel.params())
        if min(m_ii) <= 0:
            raise ConfigError(f"vessel: the inertias m - X_udot, m - Y_vdot, I_z - N_rdot must be > 0, got {m_ii}", key="vessel")
        if sim.dt >= stability.max_dt(ctl.beta, m_ii):
            raise ConfigError(
                f"simulation.dt: {sim.dt:g} s is unstable for RK4 with controller.beta = {list(ctl.beta)} "
                f"(max beta_i/m_ii = {stability.rate(ctl.beta, m_ii):.4g} 1/s); "
                f"largest stable dt = {stability.max_dt(ctl.beta, m_ii):.6g} s", key="simulation.dt")
        for i, T in enumerate(self.actuator.time_constant):
            if T > 0 and T <= stability.min_lag(sim.dt):
                raise ConfigError(
                    f"actuator.time_constant[{i}]: {T:g} s is too fast for dt = {sim.dt:g} s; "
                    f"need time_constant > {stability.min_lag(sim.dt):.6g} s (or 0 for no lag)", key=f"actuator.time_constant[{i}]")
        if ctl.sampling == "sampled":
            ratio = ctl.period / sim.dt
            if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio) or round(ratio) < 1:
                raise ConfigError(f"controller.period: {ctl.period:g} s must be a whole number (>= 1) of dt = {sim.dt:g} s steps", key="controller.period")
            if ctl.period >= stability.max_period(ctl.beta, m_ii):
                raise ConfigError(
                    f"controller.period: {ctl.period:g} s is unstable for the sampled loop "
                    f"(max beta_i/m_ii * period must be < 2); "
                    f"largest stable period = {stability.max_period(ctl.beta, m_ii):.6g} s", key="controller.period")
        if self.integrator().name == "adaptive":  # tolerances the precision can meet
            floor = 1e-6 if sim.precision == "float32" else 1e-14
            for name in ("rtol", "atol"):
                if getattr(sim, name) < floor:
                    chosen = ' (the choice of simulation.integrator = "auto" in continuous mode)' \
                        if sim.integrator == "auto" else ""
                    raise ConfigError(f"simulation.{name}: {getattr(sim, name):g} is below what {sim.precision} "
                                      f"can resolve for the adaptive integrator{chosen}; use >= {floor:g}, "
                                      f'or simulation.integrator = "rk4"', key=f"simulation.{name}")

    # -- views ------------------------------------------------------------------
    def integrator(self) -> integrators.Integrator:
        """The integrator a run uses, :class:`~jaxusv.sim.integrators.Adaptive` (with the
        [simulation] tolerances) or :class:`~jaxusv.sim.integrators.RK4`: ``simulation.integrator``
        with ``"auto"`` resolved, here and nowhere else.  The continuous law without an actuator lag has the
        fast saturation-bounded mode, which only error control resolves at a bearable cost;
        the held law (sampled mode) and a lag filter it, and fixed steps of dt serve.  Sampled
        mode always steps RK4 at dt, whatever ``simulation.integrator`` says."""
        sim = self.simulation
        if self.controller.sampling != "continuous":
            name = "rk4"
        elif sim.integrator != "auto":
            name = sim.integrator
        else:
            name = "rk4" if any(T > 0 for T in self.actuator.time_constant) else "adaptive"
        return integrators.named(name, pair=sim.pair, rtol=sim.rtol, atol=sim.atol, max_substeps=sim.max_substeps)

    def to_dict(self) -> dict:
        """The fully resolved config (every key, defaults filled in), TOML layout."""
        out = {}
        for name in SECTIONS:
            sec = getattr(self, name)
            d = {}
            for f in dataclasses.fields(sec):
                v = getattr(sec, f.name)
                if f.name == "overrides":
                    d.update(v)
                elif f.name == "params":
                    if v:
                        d["params"] = copy.deepcopy(dict(v))
                elif v is not None:
                    d[key_name(f)] = list(v) if isinstance(v, tuple) else v
            if name == "controller":
                d["ks"] = list(sec.ks_resolved(self.region))
            out[name] = d
        for name in self.pending:  # as written: no class parsed it
            out[name] = copy.deepcopy(dict(self.raw[name]))
        for name, sec in self.extra.items():
            if hasattr(sec, "to_dict"):
                out[name] = sec.to_dict()
                continue
            out[name] = {(key_name(f)): (list(getattr(sec, f.name)) if isinstance(getattr(sec, f.name), tuple)
                                          else getattr(sec, f.name))
                         for f in dataclasses.fields(sec) if getattr(sec, f.name) is not None}
        return out


def apply_changes(raw: Mapping[str, Any], changes: Mapping[str, Any]) -> dict:
    """A deep copy of the raw tables with ``{"section.key": value}`` set."""
    raw = copy.deepcopy(dict(raw))
    for dotted, value in (changes or {}).items():
        section, _, key = dotted.partition(".")
        if not key:
            raise ConfigError(f"{dotted}: expected section.key", key=dotted)
        table = raw.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}]: expected a table", key=f"[{section}]")
        table[key] = value
    return raw


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax (``1.5``, ``[1, 2, 3]``, ``true``, ``"rc"``), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignments(items) -> dict:
    """``["controller.law=rc", ...]`` -> ``{"controller.law": "rc"}``; the same key twice is refused."""
    out = {}
    for item in items or ():
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or "." not in key:
            raise ConfigError(f"--set {show(item)}: expected section.key=value", key=f"--set {key}")
        if key in out:
            raise ConfigError(f"--set {key}: given twice; give each key once", key=key)
        out[key] = parse_value(value.strip())
    return out


def load_config(source: Union[str, Path, Mapping, None] = None, changes: Optional[Mapping[str, Any]] = None,
                sections: Optional[Mapping[str, type]] = None) -> Config:
    """Read a TOML file (or take a dict; ``None`` = all defaults) and apply ``changes``;
    ``sections`` (name -> dataclass, e.g. ``jaxusv.montecarlo.SECTIONS``) as in
    :meth:`Config.from_dict`: without it a ``[montecarlo]`` or ``[tuning]`` table is kept as
    written and checked by the package that runs it."""
    if source is None:
        raw = {}
    elif isinstance(source, Mapping):
        raw = plain(source)
    elif not isinstance(source, (str, os.PathLike)):
        raise ConfigError(f"config: expected a Config, a TOML path or example name, a mapping of sections or None, "
                          f"got {type(source).__name__} {show(source)}", key="config")
    else:
        raw = read_toml(Path(examples.resolve(source)))  # a bare name such as "paper_waves": a shipped example
    return Config.from_dict(apply_changes(raw, plain(dict(changes or {}))), sections)


def read_toml(path: Path) -> dict:
    """A TOML file as a dict; every way reading it can fail is one ConfigError naming the file.
    A UTF-8 byte-order mark (as some Windows editors write) is accepted."""
    where = str(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such config file", key=where) from None
    except IsADirectoryError:
        raise ConfigError(f"{where}: is a directory, not a config file", key=where) from None
    except OSError as e:
        raise ConfigError(f"{where}: cannot read ({(e.strerror or str(e)).lower()})", key=where) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{where}: not UTF-8 text (byte {e.start}); a config is a TOML text file", key=where) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: invalid TOML: {e}", key=where) from None
