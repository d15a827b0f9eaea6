"""Run configuration: YAML -> validated, fully resolved schema (pydantic v2).

Every key has a default and a one-line description (``sphsim config`` prints the resolved
tree).  Unknown keys are errors that name the closest valid key.  ``--set a.b.c=value``
overrides are applied to the raw YAML tree before validation, values parsed as YAML.
``initial_conditions`` is validated against the chosen scenario's own parameter model.
"""
from __future__ import annotations

import difflib
import hashlib
import math
import os
from typing import Any, List, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sphsim.units import LENGTH, MASS, TIME


_MODEL_NAMES = set()   # the schema's model class names (pydantic puts a Union member's in error locations)


class ConfigError(Exception):
    """Bad input: the message names the key or file and the fix (CLI exit code 2)."""


def _numeric(ann) -> bool:
    """Whether a field annotation is int / float (or Optional / Union of them), not bool."""
    import typing
    if ann in (int, float):
        return True
    return any(a in (int, float) for a in typing.get_args(ann))


def reject_bool_numbers(model, data):
    """``mode="before"`` pass: a YAML true/false given for a numeric key becomes the string
    'True' / 'False', which the field then rejects under its own dotted key (pydantic would
    read the boolean as 1 / 0)."""
    if isinstance(data, dict):
        bad = [name for name, f in model.model_fields.items()
               if isinstance(data.get(name), bool) and _numeric(f.annotation)]
        if bad:
            data = dict(data)
            for name in bad:
                data[name] = str(data[name])
    return data


class _M(BaseModel):
    # inf / nan are never valid settings; booleans are not numbers (YAML true would be 1)
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _no_bool_numbers(cls, data):
        return reject_bool_numbers(cls, data)


class UnitsCfg(_M):
    length: str = Field("au", description="length unit: " + ", ".join(LENGTH))
    mass: str = Field("msun", description="mass unit: " + ", ".join(MASS))
    time: str = Field("yr", description="time unit: " + ", ".join(TIME))

    @field_validator("length")
    @classmethod
    def _l(cls, v):
        if v not in LENGTH:
            raise ValueError(f"unknown length unit '{v}'; choose one of {', '.join(LENGTH)}")
        return v

    @field_validator("mass")
    @classmethod
    def _m(cls, v):
        if v not in MASS:
            raise ValueError(f"unknown mass unit '{v}'; choose one of {', '.join(MASS)}")
        return v

    @field_validator("time")
    @classmethod
    def _t(cls, v):
        if v not in TIME:
            raise ValueError(f"unknown time unit '{v}'; choose one of {', '.join(TIME)}")
        return v


class DomainCfg(_M):
    periodic: bool = Field(False, description="periodic box in all directions (hydro-only runs)")
    box_size: Optional[List[float]] = Field(None, description="periodic box lengths [Lx, Ly, Lz], centred on the origin; null: the scenario's box")


class GravityCfg(_M):
    enabled: bool = Field(True, description="self-gravity on/off (off: never computed)")
    method: Literal["tree", "direct"] = Field("tree", description="tree (Barnes-Hut) or direct O(N^2) summation")
    theta: float = Field(0.7, gt=0.0, description="Barnes-Hut opening angle (0.5-0.7 accurate; >1 warns; exact forces: method: direct)")
    softening: float = Field(0.01, gt=0.0, description="Plummer-equivalent softening length (spline softening, Newtonian beyond 2.8x)")
    multipole: Literal[1, 2] = Field(2, description="1: monopole, 2: monopole + quadrupole")
    adaptive_softening: bool = Field(False, description="soften gas with its SPH support: eps = max(softening, H / 2.8), where the spline softening becomes Newtonian at H")
    softening_correction: bool = Field(True, description="with adaptive_softening: the force term that makes it conserve energy (Price & Monaghan 2007); false: without it (runs before 2026-12-15)")
    leaf_size: int = Field(16, ge=1, le=256, description="maximum particles per tree leaf")


class HydroCfg(_M):
    enabled: bool = Field(True, description="SPH hydrodynamics on/off (off: no density loop, pressure-free)")
    kernel: Literal["cubic_spline", "wendland_c2", "wendland_c4", "quintic"] = Field("cubic_spline", description="SPH kernel")
    n_neighbours: float = Field(50, gt=1, description="target neighbour count within the support radius (sets eta)")
    smoothing: Literal["adaptive", "fixed"] = Field("adaptive", description="adaptive h (grad-h SPH) or fixed h (the seed design)")
    h_tolerance: float = Field(1e-4, gt=0, lt=0.1, description="relative tolerance of the smoothing-length iteration")
    h_fixed: Optional[float] = Field(None, gt=0, description="support radius for smoothing: fixed (null: from the initial density)")


class EosCfg(_M):
    type: Literal["isothermal", "polytropic", "adiabatic", "barotropic"] = Field("adiabatic", description="equation of state")
    K: float = Field(1.0, gt=0, description="polytropic constant in P = K rho^gamma")
    gamma: float = Field(5.0 / 3.0, gt=0, description="adiabatic/polytropic index")
    cs: float = Field(1.0, gt=0, description="isothermal sound speed (isothermal, barotropic)")
    rho_crit: float = Field(1.0, gt=0, description="barotropic: density above which the gas stiffens as rho^gamma")


class ViscosityCfg(_M):
    alpha: float = Field(1.0, ge=0, le=10, description="artificial viscosity alpha (initial value if time-dependent); above 1 the Courant step shrinks by 1/alpha")
    beta: float = Field(2.0, ge=0, le=20, description="artificial viscosity beta (usually 2; multiplied by alpha internally, Morris & Monaghan 1997)")
    form: Literal["signal", "classic"] = Field("signal", description="signal: Monaghan (1997) signal velocity; classic: Monaghan & Pongracic (1985)")
    switch: Literal["none", "balsara"] = Field("balsara", description="shear-flow limiter (Balsara 1995)")
    time_dependent: bool = Field(False, description="time-dependent alpha: Morris & Monaghan (1997) decay, Rosswog et al. (2000) source")
    alpha_min: float = Field(0.1, ge=0, le=10, description="time-dependent alpha: floor")
    alpha_max: float = Field(1.0, ge=0, le=10, description="time-dependent alpha: ceiling; above 1 the Courant step shrinks by 1/alpha_max")
    conductivity: float = Field(0.0, ge=0, le=10, description="artificial conductivity alpha_u (Price 2008), 0 = off; above 1 the Courant step shrinks by 1/alpha_u")


class SinksCfg(_M):
    enabled: bool = Field(False, description="sink particle creation and accretion")
    density_threshold: float = Field(1e6, gt=0, description="gas density above which a particle may become a sink")
    accretion_radius: float = Field(0.01, gt=0, description="sink accretion radius; the sink's gravity is Newtonian outside it (softening racc / 2.8)")
    strict: bool = Field(False, description="also require an orbit that stays inside the accretion radius")
    merge: bool = Field(False, description="merge sinks whose accretion radii overlap and are bound")
    check_bound: bool = Field(True, description="apply the Bate et al. (1995) boundedness and energy tests at creation")
    gravity_softening: Literal["newtonian", "accretion_radius"] = Field(
        "newtonian", description="newtonian: sinks' gravity is Newtonian outside racc (softening racc / 2.8); "
        "accretion_radius: softening racc, Newtonian only beyond 2.8 racc (sphsim before 2026-12-15; older runs resume with it)")
    substep_forces: bool = Field(False, description="individual steps: after accretion between synchronisation "
                                 "points, bring the forces of the active neighbours and the sinks up to date before "
                                 "their kicks (global steps always do); closes accretion-dominated energy budgets "
                                 "(docs/sinks.md), ~20% more wall in configs/protostar.yaml")


class ExternalPotentialCfg(_M):
    type: Literal["point_mass", "plummer", "hernquist", "nfw", "miyamoto_nagai", "logarithmic"] = Field(
        "hernquist", description="static potential centred on the origin")
    mass: float = Field(1.0, gt=0, description="mass parameter (NFW: M_s = 4 pi rho_s r_s^3)")
    a: float = Field(1.0, gt=0, description="scale length (Plummer a, Hernquist a, NFW r_s, Miyamoto-Nagai a, logarithmic core r_c)")
    b: float = Field(0.1, ge=0, description="Miyamoto-Nagai vertical scale b")
    v0: float = Field(1.0, gt=0, description="logarithmic: asymptotic circular speed")
    q: float = Field(1.0, gt=0, description="logarithmic: axis ratio of the potential in z")


class PhysicsCfg(_M):
    gravity: GravityCfg = Field(default_factory=GravityCfg, description="self-gravity")
    hydro: HydroCfg = Field(default_factory=HydroCfg, description="SPH hydrodynamics")
    eos: EosCfg = Field(default_factory=EosCfg, description="equation of state")
    viscosity: ViscosityCfg = Field(default_factory=ViscosityCfg, description="artificial viscosity")
    sinks: SinksCfg = Field(default_factory=SinksCfg, description="sink particles")
    external_potential: Optional[ExternalPotentialCfg] = Field(None, description="static external potential, null = none")


class IntegratorCfg(_M):
    courant: float = Field(0.3, gt=0, le=1.0, description="Courant factor: dt <= courant * h / v_signal")
    eta_accel: float = Field(0.05, gt=0, le=1.0, description="acceleration criterion dt <= sqrt(eta_accel * h / |a|)")
    dt_max: Optional[float] = Field(None, gt=0, description="largest allowed step (null: snapshot_dt)")
    dt_min: float = Field(1e-12, gt=0, description="a step below this stops the run (exit 3)")
    timesteps: Literal["global", "individual"] = Field("global", description="global step, or individual power-of-two block steps (the collapse scene configs use them; README)")
    max_rungs: int = Field(12, ge=0, le=30, description="individual steps: depth of the power-of-two hierarchy")
    min_rung: int = Field(0, ge=0, le=30, description="individual steps: every particle on at least this rung (testing)")
    limiter: bool = Field(True, description="individual steps: Saitoh & Makino (2009) limiter, steps <= 4x neighbours'")
    wakeup: bool = Field(True, description="individual steps (with limiter): wake a particle whose neighbour's new step is "
                         "4x shorter than its own (Saitoh & Makino 2009; kick corrected as Durier & Dalla Vecchia 2012)")
    predict: bool = Field(True, description="individual steps: inactive neighbours enter with h and rho predicted "
                          "from div v since their last force evaluation (GADGET-2's drift)")
    reorder: bool = Field(True, description="put the gas in Morton (tree) order after every step or block, so "
                          "neighbours are close in memory (faster; particle order in snapshots changes, ids do not)")


class TimeCfg(_M):
    t_end: float = Field(1.0, gt=0, description="end time of the run")


class OutputCfg(_M):
    snapshot_dt: float = Field(0.05, gt=0, description="interval between snapshots")
    checkpoint_wall_s: float = Field(600.0, gt=0, description="wall-clock seconds between checkpoints")
    extra_fields: List[Literal["Acceleration", "Potential"]] = Field(default_factory=list, description="extra snapshot datasets")


class Config(_M):
    scenario: str = Field("protostar", description="built-in generator name (see `sphsim scenarios`) or `file`")
    description: str = Field("", description="free text")
    preset: Optional[Literal["fast", "balanced", "accurate"]] = Field(None, description="speed/accuracy preset (docs/accuracy.md); explicit keys win")
    dimensions: Literal[2, 3] = Field(3, description="3 (octree) or 2 (quadtree)")
    units: Union[Literal["code"], UnitsCfg] = Field("code", description="`code` (G = 1) or {length, mass, time}")
    domain: DomainCfg = Field(default_factory=DomainCfg, description="simulation domain")
    initial_conditions: dict = Field(default_factory=dict, description="generator keys (see `sphsim scenarios`)")
    physics: PhysicsCfg = Field(default_factory=PhysicsCfg, description="physics modules")
    integrator: IntegratorCfg = Field(default_factory=IntegratorCfg, description="time integration")
    time: TimeCfg = Field(default_factory=TimeCfg, description="run length")
    output: OutputCfg = Field(default_factory=OutputCfg, description="output cadence")

    @model_validator(mode="after")
    def _cross(self):
        p = self.physics
        if p.eos.type in ("adiabatic", "polytropic", "barotropic") and p.eos.gamma <= 1.0 and p.hydro.enabled:
            art = "an" if p.eos.type[0] in "aeiou" else "a"
            raise ValueError(f"physics.eos.gamma must be > 1 for {art} {p.eos.type} equation of state (got {p.eos.gamma}); "
                             f"use e.g. 1.6667, or eos.type: isothermal")
        if p.hydro.enabled and p.hydro.smoothing == "adaptive":
            from sphsim.physics.kernels import KERNELS, min_neighbours
            nmin = min_neighbours(self.dimensions, KERNELS[p.hydro.kernel])
            if p.hydro.n_neighbours <= nmin:
                raise ValueError(f"physics.hydro.n_neighbours = {p.hydro.n_neighbours:g} is too small for the "
                                 f"{p.hydro.kernel} kernel in {self.dimensions}D (the particle's own contribution "
                                 f"alone exceeds the target density); use more than {math.ceil(nmin)} (typical: "
                                 f"{50 if self.dimensions == 3 else 20}), or physics.hydro.smoothing: fixed")
        if self.domain.periodic and p.gravity.enabled:
            raise ValueError("periodic self-gravity is not supported: set physics.gravity.enabled: false "
                             "or domain.periodic: false")
        if self.domain.periodic and p.external_potential is not None:
            raise ValueError("physics.external_potential cannot be combined with domain.periodic: true")
        if p.sinks.enabled and not p.hydro.enabled:
            raise ValueError("physics.sinks.enabled needs physics.hydro.enabled: sinks form where the SPH density "
                             "exceeds physics.sinks.density_threshold, which nothing computes without hydro; "
                             "set physics.sinks.enabled: false (sinks already in the initial conditions then "
                             "stay as point masses)")
        if p.viscosity.alpha_max < p.viscosity.alpha_min:
            raise ValueError("physics.viscosity.alpha_max must be >= alpha_min")
        if self.domain.box_size is not None and (len(self.domain.box_size) != 3 or min(self.domain.box_size) <= 0):
            raise ValueError("domain.box_size must be three positive lengths [Lx, Ly, Lz]")
        ic = self.integrator
        if ic.dt_max is not None and ic.dt_min >= ic.dt_max:
            raise ValueError(f"integrator.dt_min = {ic.dt_min:g} must be below integrator.dt_max = {ic.dt_max:g}: "
                             f"lower dt_min (the step at which a run stops as unphysical) or raise dt_max")
        if ic.dt_max is None and ic.dt_min >= self.output.snapshot_dt:
            raise ValueError(f"integrator.dt_min = {ic.dt_min:g} must be below the largest step, output.snapshot_dt "
                             f"= {self.output.snapshot_dt:g} (integrator.dt_max is null): lower dt_min")
        if ic.min_rung > ic.max_rungs:
            raise ValueError(f"integrator.min_rung = {ic.min_rung} exceeds integrator.max_rungs = {ic.max_rungs}")
        nsnap = self.time.t_end / self.output.snapshot_dt
        if nsnap >= MAX_SNAPSHOTS:
            raise ValueError(f"output.snapshot_dt = {self.output.snapshot_dt:g} with time.t_end = {self.time.t_end:g} "
                             f"would write {nsnap:.3g} snapshots (a limit of {MAX_SNAPSHOTS:,}); raise output.snapshot_dt")
        return self


MAX_SNAPSHOTS = 100_000
for _cls in list(globals().values()):
    if isinstance(_cls, type) and issubclass(_cls, BaseModel):
        _MODEL_NAMES.add(_cls.__name__)


# ---------------------------------------------------------------------------------------
# measured in docs/accuracy.md (bench tradeoff): theta 1.8 saves <= 13% of a step for 13-45x the force error
PRESETS = {
    "fast": {"physics": {"gravity": {"theta": 1.0, "multipole": 2}}, "integrator": {"courant": 0.4}},
    "balanced": {"physics": {"gravity": {"theta": 0.7, "multipole": 2}}, "integrator": {"courant": 0.3}},
    "accurate": {"physics": {"gravity": {"theta": 0.5, "multipole": 2}}, "integrator": {"courant": 0.1}},
}


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _valid_keys(model: type, prefix: str = "") -> list[str]:
    keys = []
    for name, f in model.model_fields.items():
        full = f"{prefix}{name}"
        keys.append(full)
        ann = f.annotation
        for t in getattr(ann, "__args__", (ann,)):
            if isinstance(t, type) and issubclass(t, BaseModel):
                keys += _valid_keys(t, full + ".")
    return keys


def _closest(key: str, candidates: list[str]) -> str:
    m = difflib.get_close_matches(key, candidates, n=1, cutoff=0.5)
    if not m:
        leaf = key.rsplit(".", 1)[-1]
        leaves = {c.rsplit(".", 1)[-1]: c for c in candidates}
        mm = difflib.get_close_matches(leaf, list(leaves), n=1, cutoff=0.5)
        m = [leaves[mm[0]]] if mm else []
    return f" Did you mean '{m[0]}'?" if m else ""


def _format_errors(e: ValidationError, model: type, prefix: str, source: str, set_keys=()) -> str:
    lines = []
    cands = _valid_keys(model, prefix)
    errs = e.errors()
    # a Union field (units: code | {length, mass, time}) reports one error per member: keep the
    # mapping member's errors when there are any, and drop the member names from the key
    tagged = [err for err in errs if any(str(x).startswith("literal[") for x in err["loc"])]
    errs = [err for err in errs if err not in tagged or not any(
        o is not err and o["loc"][:1] == err["loc"][:1] for o in errs if o not in tagged)]
    for err in errs:
        parts = [str(x) for x in err["loc"] if not (isinstance(x, str) and (x.startswith("literal[")
                                                                            or x in _MODEL_NAMES))]
        loc = prefix + ".".join(parts)
        loc = loc.replace(".__root__", "")
        src = "--set" if any(loc == k or loc.startswith(k + ".") or k.startswith(loc + ".") for k in set_keys) \
            else source
        if err["type"] == "extra_forbidden":
            lines.append(f"unknown key '{loc}' in {src}.{_closest(loc, cands)}")
        elif err["type"] in ("value_error", "assertion_error") and not err["loc"]:
            lines.append(f"{err['msg'].removeprefix('Value error, ')} ({source}{' with --set' if set_keys else ''})")
        else:
            val = err.get("input")
            sval = "" if isinstance(val, dict) else f" (got {val!r})"
            if err["type"] == "int_parsing" and isinstance(val, str):
                try:
                    sval += f"; write it as a plain integer, e.g. {int(float(val))}"
                except ValueError:
                    pass
            msg = err['msg'].removeprefix('Value error, ')
            section = err["type"] in ("model_type", "dict_type", "model_attributes_type")
            if loc == "units" and section:
                msg = ("write `code` (dimensionless, G = 1) or a mapping of unit names, e.g. "
                       "{length: au, mass: msun, time: yr}")
            elif section and not isinstance(val, dict):
                sub = [c for c in cands if c.startswith(loc + ".")]
                # a key, not another section (physics -> physics.gravity.enabled, not physics.gravity)
                sub = [c for c in sub if not any(o.startswith(c + ".") for o in cands)] or sub
                if sub:
                    eg = f"--set {sub[0]}=VALUE" if src == "--set" else f"{sub[0]}"
                    msg = f"this is a section of keys, not a value; give one of its keys instead, e.g. {eg}"
            lines.append(f"key '{loc}' in {src}: {msg}{sval}.")
    return "\n".join(lines)


def _dotted_keys(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        out += _dotted_keys(v, key + ".") if isinstance(v, dict) and v else [key]
    return out


def parse_set(items: list[str] | None) -> dict:
    """Turn ``['a.b=1', 'c=[1,2]']`` into a nested dict, values parsed as YAML."""
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set '{item}' is not KEY=VALUE; write e.g. --set physics.gravity.theta=0.5")
        key, val = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"--set '{item}' has an empty key")
        try:
            v = yaml.safe_load(val) if val.strip() != "" else None
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {key}: value '{val}' is not valid YAML ({e})")
        d = out
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ConfigError(f"--set {key}: '{p}' is set twice with different shapes")
        d[parts[-1]] = v
    return out


class _DuplicateKey(yaml.YAMLError):
    def __init__(self, key, first, again):
        super().__init__(f"key '{key}' appears twice (lines {first + 1} and {again + 1})")
        self.problem, self.problem_mark = f"key '{key}' appears twice (line {first + 1} and here)", None
        self.key, self.first, self.again = key, first, again


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a mapping with the same key twice (PyYAML keeps the last one
    silently, so a second `physics:` block would replace the first without a word)."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for k, _ in node.value:
            key = self.construct_object(k, deep=deep)
            try:
                hash(key)
            except TypeError:
                continue
            if key in seen:
                raise _DuplicateKey(key, seen[key], k.start_mark.line)
            seen[key] = k.start_mark.line
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str) -> dict:
    if not os.path.exists(path):
        raise ConfigError(f"config file '{path}' does not exist: check the path (configs/ holds the built-in scenes)")
    if os.path.isdir(path):
        raise ConfigError(f"config file '{path}' is a directory: give a YAML config (e.g. configs/protostar.yaml"
                          + (f", or this run's own {os.path.join(path, 'config.yaml')}" if os.path.isfile(
                              os.path.join(path, "config.yaml")) else "") + ")")
    try:
        with open(path, "rb") as fb:
            head = fb.read(8)
    except OSError:
        head = b""
    if head.startswith(b"\x89HDF"):
        raise ConfigError(f"config file '{path}' is an HDF5 file (a snapshot or checkpoint), not a YAML config: to "
                          f"start from a snapshot use sphsim run CONFIG --from {path}")
    try:
        with open(path) as f:
            raw = yaml.load(f, Loader=_UniqueKeyLoader)
    except _DuplicateKey as e:
        raise ConfigError(f"config file '{path}': key '{e.key}' appears twice in one mapping (lines {e.first + 1} "
                          f"and {e.again + 1}); YAML would keep only the second silently: merge the two into one")
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"config file '{path}' is not valid YAML{where}: {getattr(e, 'problem', e)}. "
                          f"Fix the syntax (indentation, 'key: value' pairs) and run again.")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file '{path}' cannot be read: {e}")
    if raw is None:
        raise ConfigError(f"config file '{path}' is empty: start from one of the built-in scenes in configs/ "
                          f"(e.g. configs/protostar.yaml), or print every key with `sphsim config "
                          f"configs/protostar.yaml --explain`")
    if not isinstance(raw, dict):
        raise ConfigError(f"config file '{path}' must hold a YAML mapping of keys (scenario:, physics:, ...), "
                          f"not a {type(raw).__name__}")
    return raw


def resolve(raw: dict, overrides: dict | None = None, source: str = "config") -> dict:
    """Validate ``raw`` (+ overrides) and return the fully resolved config as a plain dict.
    Errors name the key and where it was given: ``source`` (the file) or ``--set``."""
    set_keys = _dotted_keys(overrides or {})
    raw = _deep_merge(raw, overrides or {})
    preset = raw.get("preset")
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"key 'preset' in {'--set' if 'preset' in set_keys else source}: unknown preset "
                              f"'{preset}'; choose fast, balanced or accurate")
        raw = _deep_merge(PRESETS[preset], raw)
    try:
        cfg = Config.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(_format_errors(e, Config, "", source, set_keys))
    from sphsim.scenarios.base import all_scenarios
    scen = all_scenarios()
    if cfg.scenario not in scen and cfg.scenario != "file":
        raise ConfigError(f"key 'scenario' in {'--set' if 'scenario' in set_keys else source}: unknown scenario "
                          f"'{cfg.scenario}'."
                          f"{_closest(cfg.scenario, list(scen))} Run `sphsim scenarios` for the list, or use `file`.")
    if cfg.scenario == "file":
        from sphsim.scenarios.file import Params as FileParams
        pmodel = FileParams
    else:
        pmodel = scen[cfg.scenario].params
    try:
        ic = pmodel.model_validate(cfg.initial_conditions)
    except ValidationError as e:
        raise ConfigError(_format_errors(e, pmodel, "initial_conditions.", source, set_keys))
    out = cfg.model_dump(mode="json")
    out["initial_conditions"] = ic.model_dump(mode="json")
    # canonical key order for printing
    order = list(Config.model_fields)
    return {k: out[k] for k in order}


# which equations of state read which physics.eos key (sphsim/physics/eos.py)
EOS_KEYS = {"K": ("polytropic",), "cs": ("isothermal", "barotropic"),
            "rho_crit": ("barotropic", "isothermal"),   # isothermal: the zero of e_therm (cs^2 ln(rho/rho_crit))
            "gamma": ("adiabatic", "polytropic", "barotropic")}


def unused_key(key: str, cfg: dict) -> Optional[str]:
    """Why the dotted ``key`` has no effect on a run of the resolved ``cfg`` (None if it has):
    an EOS constant the chosen equation of state does not read, a key of a module that is
    switched off, the time-dependent viscosity's bounds without the switch, the block-step
    hierarchy with global steps."""
    ph = cfg["physics"]
    parts = key.split(".")
    if parts[:2] == ["physics", "eos"] and len(parts) == 3 and parts[2] in EOS_KEYS:
        t = ph["eos"]["type"]
        if t not in EOS_KEYS[parts[2]]:
            return (f"{key} has no effect with physics.eos.type {t} (it is read by "
                    f"{' and '.join(EOS_KEYS[parts[2]])})")
    # keys a switched-off module's neighbours still read: the hydro tree's leaf size, the sink
    # checks' softening (sinks on, gravity off), the radius given to file sinks without one
    still_read = {"leaf_size"} | ({"softening", "adaptive_softening"} if ph["sinks"]["enabled"] else set())
    for mod, keep in (("gravity", still_read), ("sinks", {"accretion_radius"})):
        if (parts[:2] == ["physics", mod] and len(parts) == 3 and parts[2] != "enabled" and parts[2] not in keep
                and not ph[mod]["enabled"]):
            return f"{key} has no effect: physics.{mod}.enabled is false"
    if key in ("physics.viscosity.alpha_min", "physics.viscosity.alpha_max") and not ph["viscosity"]["time_dependent"]:
        return f"{key} has no effect: physics.viscosity.time_dependent is false"
    if key in ("integrator.max_rungs", "integrator.min_rung", "integrator.predict") \
            and cfg["integrator"]["timesteps"] != "individual":
        return f"{key} has no effect with integrator.timesteps global"
    if key == "initial_conditions.alpha_therm" and ph["eos"]["type"] != "adiabatic":
        # it sets u = (3/2) c_s^2, which only an adiabatic gas reads; the others follow
        # physics.eos.cs (the run warns at its start if the two disagree)
        return (f"{key} has no effect on the dynamics with physics.eos.type {ph['eos']['type']}: the gas follows "
                f"physics.eos.cs (c_s^2 = (2/3) alpha_therm |E_grav| / M); vary physics.eos.cs with it "
                f"(--zip), or use an adiabatic EOS")
    return None


def unused_keys(path: str, sets: list[str] | None, cfg: dict) -> list[str]:
    """``unused_key`` for every key the config file or ``--set`` gives explicitly."""
    raw = _deep_merge(load_yaml(path), parse_set(sets))
    # (alpha_therm is checked against physics.eos.cs by the run itself, which knows E_grav)
    return [w for w in (unused_key(k, cfg) for k in _dotted_keys(raw) if k != "initial_conditions.alpha_therm") if w]


def preset_note(path: str, sets: list[str] | None = None) -> Optional[str]:
    """A note naming the keys of the config's preset that the config (or --set) gives
    explicitly (explicit keys win), or None when there is no preset or nothing is overridden."""
    raw = _deep_merge(load_yaml(path), parse_set(sets))
    preset = raw.get("preset")
    if preset not in PRESETS:
        return None
    keys = [k for k in _dotted_keys(PRESETS[preset]) if _lookup(raw, k) is not None]
    if not keys:
        return None
    took = [k for k in _dotted_keys(PRESETS[preset]) if k not in keys]
    return (f"note: preset {preset}: {', '.join(keys)} given explicitly (explicit keys win); "
            + (f"from the preset: {', '.join(took)}" if took else "nothing is taken from the preset"))


def _lookup(d: dict, key: str):
    for p in key.split("."):
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def load_config(path: str, sets: list[str] | None = None, from_snapshot: Optional[str] = None) -> dict:
    """The resolved config of the file ``path`` with ``--set`` overrides. ``from_snapshot``
    (``sphsim run --from FILE``): the run starts from that snapshot instead of the config's
    initial conditions, i.e. ``scenario: file`` with ``initial_conditions: {path: FILE}``
    (``--set initial_conditions.*`` still applies)."""
    raw = load_yaml(path)
    if from_snapshot is not None:
        raw = dict(raw)
        raw["scenario"] = "file"
        raw["initial_conditions"] = {"path": from_snapshot}
    return resolve(raw, parse_set(sets), source=f"'{path}'")


def dump_yaml(cfg: dict) -> str:
    return yaml.safe_dump(cfg, sort_keys=False, default_flow_style=False, width=100)


def physics_hash(cfg: dict) -> str:
    """Hash of everything that must match for an exact resume (all but time.t_end and output.*)."""
    c = {k: v for k, v in cfg.items() if k not in ("output", "time", "description")}
    return hashlib.sha256(yaml.safe_dump(c, sort_keys=True).encode()).hexdigest()[:16]


# keys added after runs were made with an earlier sphsim, with the value that reproduces
# the behaviour of those runs: a resumed old run continues with the physics it started with
LEGACY_VALUES = {"integrator.predict": False, "physics.sinks.gravity_softening": "accretion_radius",
                 "physics.sinks.substep_forces": False, "physics.gravity.softening_correction": False}


def fill_legacy(old: dict, new: dict) -> list[str]:
    """For each key of ``LEGACY_VALUES`` missing from an old run's config ``old``, set it in
    both configs to its legacy value (in place).  Returns the keys filled."""
    filled = []
    for key, val in LEGACY_VALUES.items():
        *path, name = key.split(".")
        o, n = old, new
        for p in path:
            o = o.get(p) if isinstance(o, dict) else None
            n = n.get(p) if isinstance(n, dict) else None
        if not isinstance(o, dict) or not isinstance(n, dict):
            continue
        if name not in o:
            o[name] = val
            n[name] = val
            filled.append(key)
        elif o.get(name) == val and n.get(name) == _default_of(key) and val != _default_of(key):
            # an earlier resume wrote the legacy value into the run's config.yaml; the config
            # at hand holds the present default, i.e. does not set the key: the run goes on as
            # it started
            n[name] = val
    return filled


def legacy_conflict(run_cfg: dict, path: str, sets: list[str] | None, resolved: dict) -> Optional[str]:
    """On ``--resume``: a key of ``LEGACY_VALUES`` that the run's own config ``run_cfg``
    predates (so it continues with the legacy value) but that the config file or ``--set``
    gives explicitly with another value. The message, or None."""
    raw = _deep_merge(load_yaml(path), parse_set(sets))
    for key, val in LEGACY_VALUES.items():
        if _lookup(raw, key) is None:
            continue
        d = run_cfg
        for p in key.split(".")[:-1]:
            d = d.get(p) if isinstance(d, dict) else None
        if isinstance(d, dict) and key.split(".")[-1] not in d:
            want = _lookup(resolved, key)
            if want != val:
                return (f"--resume: the run predates {key} and continues with {key} = {val!r}, as it started, "
                        f"but the config gives {want!r}: drop the key to resume, or go on with it from the run's "
                        f"last snapshot in a new run (sphsim run CONFIG --from SNAPSHOT --out NEW_DIR)")
    return None


def _default_of(key: str):
    model = Config
    for part in key.split("."):
        f = model.model_fields[part]
        sub = [t for t in getattr(f.annotation, "__args__", (f.annotation,))
               if isinstance(t, type) and issubclass(t, BaseModel)]
        if sub:
            model = sub[0]
        else:
            return f.default_factory() if f.default_factory else f.default
    return None


def resume_mismatch(old: dict, new: dict, prefix: str = "") -> Optional[str]:
    """First dotted key (outside time.t_end, output.*, description) whose value differs;
    ``scenario`` and ``dimensions`` first (another scenario differs in many keys, and the
    scenario is the one to name)."""
    first = [k for k in ("scenario", "dimensions") if not prefix and (k in old or k in new)]
    for k in first + sorted((set(old) | set(new)) - set(first)):
        full = f"{prefix}{k}"
        if full in ("time.t_end", "description") or full.startswith("output"):
            continue
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            r = resume_mismatch(a, b, full + ".")
            if r:
                return r
        elif a != b:
            return full
    return None


def describe_keys(model: type = Config, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(dotted key, default, description) for every key, for docs and `sphsim config --explain`."""
    rows = []
    for name, f in model.model_fields.items():
        full = f"{prefix}{name}"
        ann = f.annotation
        sub = [t for t in getattr(ann, "__args__", (ann,)) if isinstance(t, type) and issubclass(t, BaseModel)]
        if sub:
            rows.append((full, None, f.description or ""))
            rows += describe_keys(sub[0], full + ".")
        else:
            d = f.default_factory() if f.default_factory else f.default
            rows.append((full, d, f.description or ""))
    return rows
