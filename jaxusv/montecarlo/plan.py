"""The plan of a run: gain sets, laws, chunks and jobs (pure data, validated; no computation)."""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from typing import Callable, Mapping, NamedTuple, Optional

import numpy as np

from .. import __version__
from ..config import BUILTIN_LAWS, Config, ConfigError, Controller, parse_section
from ..model import law as lw
from ..model import stability
from ..model import vessel as vs
from ..model.law import Law
from ..sim.rollout import Params, Settings, carry_bytes
from ..sim.scenario import gains as scenario_gains
from ..sim.scenario import params as scenario_params
from ..sim.scenario import resolve_law
from ..sim.scenario import settings as scenario_settings
from .keys import FIXED_STEP_LANE, GAIN_KEYS, MonteCarloKeys

#: Normal draws are bounded at this many standard deviations for the stability check.
NORMAL_CHECK_SIGMAS = 4.0
MAX_TRAJECTORIES = 2**31 - 1
#: Every gain set is validated as a config (~1 ms each) and replicated on every device.
MAX_GAIN_SETS = 10_000
#: The scan carries of one vmapped block (``lane`` trajectories, on one device) must fit in this.
MAX_BLOCK_BYTES = 2**30

_carry_bytes = functools.lru_cache(maxsize=64)(carry_bytes)  # traces the carry: once per Settings


@dataclass
class GainSet:
    index: int          # position among all gain sets (the explicit list first, then the grid)
    source: str         # "controller" | "montecarlo.gains[i]" | "montecarlo.grid[j]"
    overrides: dict     # the keys this set gives
    law: Optional[str]  # None: runs under every law of the plan
    controller: dict    # its resolved [controller] values (ks resolved); a user law's: {"law", "params"}
    gains: object       # the law's params (NumPy leaves): a model.control.Gains for RC / NTTC

    @property
    def label(self) -> str:
        items = [(k, v) for k, v in self.overrides.items() if k != "law"]
        return ", ".join(f"{k}={v}" for k, v in items) or "nominal"

    def describe(self, law: Optional[str] = None) -> dict:
        """As run under ``law`` (a set without its own law runs under every law of the plan)."""
        controller = {**self.controller, "law": law} if law else self.controller
        return {"index": self.index, "source": self.source, "label": self.label,
                "overrides": self.overrides, "controller": controller}


@dataclass
class LawPlan:
    law: str
    gain_sets: list
    settings: Settings  # record=False
    shape: tuple        # (G, L, P, S)
    chunks: list        # [(start, stop)]

    @property
    def n(self) -> int:
        return math.prod(self.shape)


class Job(NamedTuple):
    law: str
    kind: str    # "chunk" | "record"
    number: int
    start: int
    stop: int

    @property
    def name(self) -> str:
        return f"{self.law}-record.npz" if self.kind == "record" else f"{self.law}-{self.number:05d}.npz"


@dataclass
class Plan:
    cfg: Config
    mc: MonteCarloKeys
    seed: int
    spreads: np.ndarray  # (L, 23)
    laws: list           # [LawPlan]
    nominal: Params
    chunk_size: int      # rounded up to a multiple of lane
    n_record: int
    fingerprint: str
    user_law: Optional[Law] = None  # the user law (a jaxusv.Law or a law_fn) the plan runs, if any

    @property
    def n(self) -> int:
        return sum(lp.n for lp in self.laws)

    def law(self, name: str) -> LawPlan:
        return next(lp for lp in self.laws if lp.law == name)

    def jobs(self) -> list:
        out = [Job(lp.law, "chunk", i, a, b) for lp in self.laws for i, (a, b) in enumerate(lp.chunks)]
        if self.n_record:
            out += [Job(lp.law, "record", 0, 0, self.n_record) for lp in self.laws]
        return out


def _base_config(cfg: Config) -> Config:
    """The run's config without its application sections, checked by the config's own rules."""
    base = dataclasses.replace(cfg, extra={})
    base.check()
    return base


#: Config rules whose key is not the gain that breaks them: the RK4 and sampled-loop bounds
#: (simulation.dt, controller.period) depend on beta; a given ks bound on omega and sigma.
_CAUSES = {"simulation.dt": ("beta",), "controller.period": ("beta",), "controller.ks": ("omega", "sigma")}


def _culprit(key: str, overrides: Mapping) -> str:
    """The gain-set key behind a ConfigError on ``key`` (e.g. "controller.beta[1]" -> "beta")."""
    name = key.partition("[")[0]
    section, _, field_name = name.partition(".")
    own = (field_name,) if section == "controller" else ()
    return next((k for k in own + _CAUSES.get(name, ()) if k in overrides), next(iter(overrides)))


def with_gains(base: Config, overrides: Mapping, where: Mapping) -> Config:
    """``base`` with a gain set's [controller] values, each validated by the rules of its
    config key; a ConfigError names where the user wrote the value (``where[key]``)."""
    if not overrides:
        return base
    try:
        given = parse_section("controller", Controller, overrides)
        cfg = dataclasses.replace(base, controller=dataclasses.replace(
            base.controller, **{k: getattr(given, k) for k in overrides}))
        cfg.check()
    except ConfigError as e:
        at = where[_culprit(e.key or "", overrides)]
        raise ConfigError(f"{at}: {e}", key=at) from None
    return cfg


def _entries(mc: MonteCarloKeys) -> list:
    """(source, {key: value}, {key: where the user wrote it}) of every gain set."""
    entries = []
    for i, table in enumerate(mc.gains):
        entries.append((f"montecarlo.gains[{i}]", dict(table), {k: f"montecarlo.gains[{i}].{k}" for k in table}))
    if mc.grid:
        keys = list(mc.grid)
        for j, combo in enumerate(itertools.product(*(range(len(mc.grid[k])) for k in keys))):
            d = {k: mc.grid[k][c] for k, c in zip(keys, combo)}
            entries.append((f"montecarlo.grid[{j}]", d, {k: f"montecarlo.grid.{k}[{c}]" for k, c in zip(keys, combo)}))
    return entries or [("controller", {}, {})]


def gain_sets(mc: MonteCarloKeys, base: Config) -> list:
    """Every gain set of a built-in law (or a law_fn), validated as a full config would be
    (ConfigError names the montecarlo key)."""
    out = []
    for index, (source, d, where) in enumerate(_entries(mc)):
        for k in d:
            if k not in GAIN_KEYS:
                raise ConfigError(f"{where[k].partition('[')[0] if source.startswith('montecarlo.grid') else where[k]}: "
                                  f"not a gain-set key of law {base.controller.law!r}; allowed: {', '.join(GAIN_KEYS)} "
                                  "(a jaxusv.Law's params are keys when it runs: controller.law = \"module:attribute\" "
                                  "or law=)", key=where[k])
        cfg_g = with_gains(base, d, where)
        ctl = cfg_g.to_dict()["controller"]
        out.append(GainSet(index, source, d, d.get("law"), ctl, scenario_gains(cfg_g)))
    return out


def user_gain_sets(mc: MonteCarloKeys, law: Law) -> list:
    """Every gain set of a user law: its keys are the law's param names, each value checked
    against the default's shape (ConfigError names the montecarlo key)."""
    out = []
    for index, (source, d, where) in enumerate(_entries(mc)):
        values = {}
        for k, v in d.items():
            if k == "law":
                at = "montecarlo.grid.law" if source.startswith("montecarlo.grid") else where[k]
                raise ConfigError(f"{at}: a gain set cannot name a law when the user law {law.name!r} runs", key=at)
            try:
                values[k] = lw.checked_param(law, k, v)
            except lw.LawError as e:
                at = where[k].partition("[")[0] if k not in law.param_names and source.startswith("montecarlo.grid") \
                    else where[k]
                raise ConfigError(f"{at}: {e}", key=at) from None
        params = law.with_params(values).params
        shown = {k: np.asarray(v).tolist() for k, v in (params.items() if isinstance(params, dict)
                                                        else params._asdict().items())}
        out.append(GainSet(index, source, d, None, {"law": law.name, "params": shown}, params))
    return out


def _check_stability(mc: MonteCarloKeys, base: Config, sets: list, spreads: np.ndarray) -> None:
    """The RK4 and sampled-loop stability bounds for the lightest perturbed vessel of every level and gain set."""
    k = 1.0 if mc.distribution == "uniform" else NORMAL_CHECK_SIGMAS
    dt, ctl = base.simulation.dt, base.controller
    vessel = base.vessel.params()
    for l, spread in enumerate(spreads):
        if not spread.any():
            continue
        where = f"montecarlo.spread[{l}]" if len(spreads) > 1 else "montecarlo.spread"
        m_ii = stability.lightest_inertias(vessel, dict(zip(vs.COEFFICIENTS, k * spread)))
        if min(m_ii) <= 0:
            raise ConfigError(f"{where}: perturbed inertias m - X_udot, m - Y_vdot, I_z - N_rdot can reach "
                              f"{tuple(round(m, 6) for m in m_ii)} (must stay > 0)", key=where)
        for gs in sets:
            max_dt = stability.max_dt(gs.gains.beta, m_ii)
            if dt >= max_dt:
                raise ConfigError(
                    f"{where}: the lightest perturbed vessel makes dt = {dt:g} s unstable for RK4 with gain set "
                    f"{gs.index} (beta = {list(gs.controller['beta'])}); largest stable dt = {max_dt:.6g} s", key=where)
            max_period = stability.max_period(gs.gains.beta, m_ii)
            if ctl.sampling == "sampled" and ctl.period >= max_period:
                raise ConfigError(
                    f"{where}: the lightest perturbed vessel makes controller.period = {ctl.period:g} s unstable "
                    f"with gain set {gs.index}; largest stable period = {max_period:.6g} s", key=where)


def fingerprint(cfg: Config, chunk_size: int, law: Optional[Law] = None) -> str:
    """The identity of a run's results; a user law enters by :func:`jaxusv.model.law.fingerprint`
    (name, origin, code, params, state), so resuming it without the law, or with another, is refused."""
    run = {"config": cfg.to_dict(), "chunk_size": chunk_size, "version": __version__}
    if law is not None:
        run["law"] = lw.fingerprint(law)
    blob = json.dumps(run, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _user_laws(mc: MonteCarloKeys, sets: list, law: Law, given: str) -> list:
    """The one law of a run with a user law: its name; config keys naming laws are refused."""
    if mc.laws is not None:
        raise ConfigError(f"montecarlo.laws: {list(mc.laws)} cannot be run with {given} (the user law {law.name!r} "
                          "replaces controller.law); leave montecarlo.laws out", key="montecarlo.laws")
    named = next((gs for gs in sets if gs.law is not None), None)
    if named is not None:
        where = "montecarlo.grid.law" if named.source.startswith("montecarlo.grid") else f"{named.source}.law"
        raise ConfigError(f"{where}: a gain set cannot name a law when {given} is given", key=where)
    return [law.name]


def make_plan(cfg: Config, mc: Optional[MonteCarloKeys] = None, law_fn: Optional[Callable] = None,
              law: Optional[Law] = None) -> Plan:
    """Validate and lay out a Monte Carlo run (no computation).  ``law``: a :class:`jaxusv.Law` run
    in place of ``controller.law`` (its params are the gain-set keys); ``law_fn``: the older form of
    a user law, run under the name "user" (gain-set keys: the config's gains)."""
    cfg = cfg.with_sections({"montecarlo": MonteCarloKeys})  # a table loaded unparsed: parsed here, checked below
    mc = mc if mc is not None else cfg.extra.get("montecarlo", MonteCarloKeys())
    base = _base_config(cfg)
    # The lane the run is compiled with, given or the integrator's default.  The resolved section is
    # the config's, so the fingerprint and the manifest record the lane the results are made with; a
    # config without [montecarlo] at lane 256 (every run's lane before the default went by integrator)
    # keeps the identity it had, so its runs still resume.
    mc = mc.resolved(base.integrator())
    if "montecarlo" in cfg.extra or mc.lane != FIXED_STEP_LANE:
        cfg = dataclasses.replace(cfg, extra={**cfg.extra, "montecarlo": mc})
    user = None
    if law is not None or law_fn is not None or base.controller.law not in BUILTIN_LAWS:
        user = resolve_law(base, law, law_fn)
    n_sets = len(mc.gains) + (math.prod(len(v) for v in mc.grid.values()) if mc.grid else 0)
    if n_sets > MAX_GAIN_SETS:
        where = "montecarlo.grid" if mc.grid else "montecarlo.gains"
        raise ConfigError(f"{where}: {n_sets} gain sets; at most {MAX_GAIN_SETS} (each is validated and "
                          "replicated on every device): split the sweep into several runs", key=where)
    by_params = user is not None and law_fn is None  # a Law's gain sets name its params
    sets = user_gain_sets(mc, user) if by_params else gain_sets(mc, base)
    spreads = mc.level_spreads()
    if not by_params:  # the stability bounds are the built-in laws' (beta)
        _check_stability(mc, base, sets, spreads)

    if user is not None:
        laws = _user_laws(mc, sets, user, "law_fn" if law_fn is not None else f"the law {user.name!r}")
    else:
        laws = list(mc.laws) if mc.laws is not None else [base.controller.law]
    for gs in sets:
        if gs.law is not None and gs.law not in laws:
            laws.append(gs.law)
    L, P, S = len(mc.spread), mc.perturbations, mc.seeds
    if mc.nominal_first and P == 1 and spreads.any():
        raise ConfigError("montecarlo.nominal_first: with perturbations = 1 every trajectory would be nominal; "
                          "use perturbations >= 2, or a spread level 0 for the nominal vessel",
                          key="montecarlo.nominal_first")
    chunk = -(-mc.chunk_size // mc.lane) * mc.lane
    plans = []
    for law in laws:
        members = [gs for gs in sets if gs.law in (None, law)]
        if not members:
            if mc.laws is not None and law in mc.laws:
                raise ConfigError(f"montecarlo.laws: {law!r} has no gain set (every gain set names another law)",
                                  key="montecarlo.laws")
            continue
        shape = (len(members), L, P, S)
        n = math.prod(shape)
        if n > MAX_TRAJECTORIES:
            raise ConfigError(f"montecarlo: {n} trajectories for law {law!r}; at most {MAX_TRAJECTORIES}",
                              key="montecarlo")
        if user is not None:
            s = scenario_settings(base, law=user, record=False)
        else:
            s = scenario_settings(dataclasses.replace(base, controller=dataclasses.replace(base.controller, law=law)),
                                  record=False)
        per_trajectory = _carry_bytes(s)
        if mc.lane * per_trajectory > MAX_BLOCK_BYTES:
            raise ConfigError(f"montecarlo.lane: {mc.lane} trajectories per block need at least "
                              f"{mc.lane * per_trajectory / 2**20:.4g} MiB of scan carry ({per_trajectory} bytes each); "
                              f"at most {MAX_BLOCK_BYTES // 2**20} MiB: use lane <= {MAX_BLOCK_BYTES // per_trajectory}",
                              key="montecarlo.lane")
        plans.append(LawPlan(law, members, s, shape, [(a, min(a + chunk, n)) for a in range(0, n, chunk)]))
    n_min = min(lp.n for lp in plans)
    if mc.record > n_min:
        raise ConfigError(f"montecarlo.record: {mc.record} exceeds the {n_min} trajectories of a law",
                          key="montecarlo.record")
    seed = mc.seed if mc.seed is not None else base.simulation.seed
    nominal = scenario_params(base, user if user is not None else plans[0].settings.law)
    return Plan(cfg, mc, seed, spreads, plans, nominal, chunk, mc.record, fingerprint(cfg, chunk, user), user)

