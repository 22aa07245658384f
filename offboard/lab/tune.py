"""``offboard tune SPEC.toml``: controller gains tuned with Optuna, fairly, on Dask.

Every controller named in the spec gets its own Optuna study with the same trial budget,
the same profiles and the same seeds (the fairness rule of Table I); its objective is
the mean of one campaign figure (default the steady-state horizontal RMSE,
``offboard.lab.stats``) over profiles x seeds, under constraints: motor saturation, and
on a step profile the overshoot and the response time. A trial that breaks a constraint
is kept but infeasible (Optuna's constrained TPE), so the best trial is the best
*usable* tuning, not one that only suits the circle. Gains are written as a controller
TOML (the tables of ``offboard/config/defaults/controller.toml``) that ``offboard
evaluate --gains``, ``offboard fly --gains`` and a campaign's ``gains`` key read.

    [tune]
    name = "pid_circle"
    controllers = ["pid"]
    profiles = ["../aggressive_circle.toml"]
    seeds = [0, 1]
    duration_s = 12.0
    trials = 40                      # per controller
    step_profile = "../step.toml"    # optional constraint profile (seed 0)
    max_step_overshoot_m = 0.3
    max_step_response_s = 4.0
    max_motor_saturation = 0.05
    storage = ""                     # default sqlite:///<name>.optuna.sqlite beside the spec
    output_dir = ""                  # default <name>-gains/ beside the spec

    [params.pid]                     # dotted key in the controller TOML -> range
    "pid.pos_p_per_s" = { low = 0.5, high = 4.0, scale = [1.0, 1.0, 1.0] }
    "pid.vel_p_per_s" = { low = 2.0, high = 16.0, scale = [1.0, 1.0, 1.5], log = true }

A range sets a number, or, with ``scale``, a 3-vector ``value x scale``. The study lives
in the storage (SQLite by default, any SQLAlchemy database URL for a cluster), so a tune
started again resumes and stops at the budget; trials run in parallel as Dask tasks, one
optimizer loop per worker sharing the study through the storage (how Optuna is run
distributed), each worker's sampler seeded differently.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offboard.config.schema import ConfigError, Field, load_toml, read_table
from offboard.control.cascade import CONTROLLERS
from offboard.lab.stats import FIGURE_FUNCS

TUNE_FIELDS = (
    Field("name", str, doc="the tuning's name"),
    Field("controllers", list, doc="controllers tuned, each with the same budget"),
    Field("profiles", list, doc="mission profiles the objective averages over"),
    Field("duration_s", float, 0.0, 0.0, 3600.0, "s", doc="truncate runs (0: full)"),
    Field("trials", int, 40, 1, 100000, doc="trials per controller"),
    Field("sampler_seed", int, 0, 0, 2**31 - 1, doc="the samplers' seed"),
    Field("objective", str, "ss_rmse_xy_m", choices=tuple(FIGURE_FUNCS),
          doc="campaign figure minimised (mean over profiles x seeds)"),
    Field("max_motor_saturation", float, 0.05, 0.0, 1.0, doc="constraint, every run"),
    Field("step_profile", str, "", doc="a step profile flown as a constraint (seed 0)"),
    Field("max_step_overshoot_m", float, 0.3, 0.0, 100.0, "m", doc="constraint"),
    Field("max_step_response_s", float, 4.0, 0.0, 3600.0, "s", doc="constraint"),
    Field("storage", str, "", doc="Optuna storage URL (default: SQLite beside the spec)"),
    Field("output_dir", str, "", doc="where the tuned gain files go"),
)
RANGE_FIELDS = (
    Field("low", float, doc="lower bound"),
    Field("high", float, doc="upper bound"),
    Field("log", bool, False, doc="sample on a log scale"),
    Field("scale", list, [], doc="a 3-vector: value x scale per component"),
)
SECTIONS = (Field("tune", dict), Field("params", dict))


@dataclass(frozen=True)
class ParamRange:
    key: str  # dotted key in the controller TOML
    low: float
    high: float
    log: bool
    scale: tuple[float, ...]  # () for a number

    def value(self, x: float) -> float | list[float]:
        return [x * s for s in self.scale] if self.scale else x


@dataclass(frozen=True)
class TuneSpec:
    name: str
    path: Path
    controllers: tuple[str, ...]
    profiles: tuple[Path, ...]
    seeds: tuple[int, ...]
    duration_s: float
    trials: int
    sampler_seed: int
    objective: str
    max_motor_saturation: float
    step_profile: Path | None
    max_step_overshoot_m: float
    max_step_response_s: float
    storage: str
    output_dir: Path
    params: Mapping[str, tuple[ParamRange, ...]]


def load_tune(path: str | Path) -> TuneSpec:
    """Read and check the tuning spec (ConfigError naming the file and dotted key)."""
    from offboard.config.controller import load_controller_config
    from offboard.lab.campaign import _seeds

    path = Path(path).resolve()
    file = str(path)
    doc = read_table(load_toml(path), SECTIONS, "", file)
    table = dict(doc["tune"])
    seeds = _seeds(table.pop("seeds", [0, 1]), file, "tune.seeds")
    t = read_table(table, TUNE_FIELDS, "tune", file)
    bad = [c for c in t["controllers"] if c not in CONTROLLERS]
    if bad or not t["controllers"]:
        raise ConfigError(file, f"tune.controllers: unknown {bad or '(empty)'} (allowed: "
                          f"{', '.join(CONTROLLERS)})", "tune.controllers")
    if not t["profiles"]:
        raise ConfigError(file, "tune.profiles is empty", "tune.profiles")
    params: dict[str, tuple[ParamRange, ...]] = {}
    for c in t["controllers"]:
        table = doc["params"].get(c)
        if not isinstance(table, Mapping) or not table:
            raise ConfigError(file, f"[params.{c}] must list the gains to tune", f"params.{c}")
        ranges = []
        for key, r in table.items():
            where = f"params.{c}.{key}"
            rr = read_table(r, RANGE_FIELDS, where, file)
            scale = tuple(float(x) for x in rr["scale"])
            if not rr["low"] < rr["high"] or (rr["log"] and rr["low"] <= 0.0) or \
                    len(scale) not in (0, 3):
                raise ConfigError(file, f"{where}: need low < high (> 0 with log) and a "
                                  "scale of 3 numbers or none", where)
            ranges.append(ParamRange(key, rr["low"], rr["high"], rr["log"], scale))
        for probe in ("low", "high"):  # both corners must be valid gains
            over = gains_table({p.key: p.value(getattr(p, probe)) for p in ranges})
            try:
                load_controller_config(over, file)
            except ConfigError as exc:
                raise ConfigError(file, f"[params.{c}] at its {probe} corner: {exc.message}",
                                  f"params.{c}") from None
        params[c] = tuple(ranges)
    step = (path.parent / t["step_profile"]).resolve() if t["step_profile"] else None
    storage = t["storage"] or f"sqlite:///{path.parent / (t['name'] + '.optuna.sqlite')}"
    if storage.startswith("sqlite:///"):  # SQLite does not create the folder itself
        Path(storage.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    out = path.parent / (t["output_dir"] or f"{t['name']}-gains")
    return TuneSpec(t["name"], path, tuple(t["controllers"]),
                    tuple((path.parent / p).resolve() for p in t["profiles"]), seeds,
                    t["duration_s"], t["trials"], t["sampler_seed"], t["objective"],
                    t["max_motor_saturation"], step, t["max_step_overshoot_m"],
                    t["max_step_response_s"], storage, out, params)


def gains_table(values: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted keys -> the nested tables of a controller TOML."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def write_gains(path: Path, tables: Mapping[str, Any], header: str) -> Path:
    """A controller TOML with ``tables`` (numbers and 3-vectors), comments on top."""
    lines = [f"# {line}" for line in header.splitlines()]

    def emit(prefix: str, node: Mapping[str, Any]) -> None:
        leaves = {k: v for k, v in node.items() if not isinstance(v, Mapping)}
        if leaves:
            lines.append(f"\n[{prefix}]")
            for k, v in leaves.items():
                text = ("[" + ", ".join(f"{x:.6g}" for x in v) + "]"
                        if isinstance(v, list | tuple) else f"{v:.6g}")
                lines.append(f"{k} = {text}")
        for k, v in node.items():
            if isinstance(v, Mapping):
                emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", tables)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).lstrip("\n") + "\n")
    return path


# -- one trial ---------------------------------------------------------------------------------

def evaluate_gains(spec: TuneSpec, controller: str, gains: Mapping[str, Any]
                   ) -> tuple[float, dict[str, float], dict[str, float]]:
    """(objective, constraint values (<= 0 satisfied), figures) of ``gains``."""
    from offboard.lab.campaign import RunSpec, run_one

    figure = FIGURE_FUNCS[spec.objective]
    values, saturation = [], []
    for p in spec.profiles:
        for s in spec.seeds:
            row = run_one(RunSpec("tune", str(p), 0, (), controller, s, spec.duration_s),
                          gains)
            values.append(figure(row))
            saturation.append(row["motor_saturation_fraction"])
    figures = {"objective": float(np.mean(values)), "max_motor_saturation": max(saturation)}
    constraints = {"motor_saturation": max(saturation) - spec.max_motor_saturation}
    if spec.step_profile is not None:
        overshoot, response = step_response(spec, controller, gains)
        figures |= {"step_overshoot_m": overshoot, "step_response_s": response}
        constraints |= {"step_overshoot": overshoot - spec.max_step_overshoot_m,
                        "step_response": response - spec.max_step_response_s}
    if not math.isfinite(figures["objective"]):
        figures["objective"] = 1e6
        constraints = {"finite": 1.0}
    return figures["objective"], constraints, figures


def step_response(spec: TuneSpec, controller: str, gains: Mapping[str, Any]
                  ) -> tuple[float, float]:
    """Overshoot past the step's target along its direction [m] and the response time
    (the slower horizontal axis) [s], seed 0."""
    from offboard.config.controller import profile_controller_config
    from offboard.config.profile import load_profile
    from offboard.lab.evaluate import profile_vehicle, score_trace
    from sitl_plant.lockstep import LoopRates, run_closed_loop

    profile = load_profile(spec.step_profile)
    cfg = profile_controller_config(profile, None, gains)
    r = profile.rates
    tr = run_closed_loop(controller, cfg, profile_vehicle(profile), profile.trajectory,
                         profile.wind, profile.sensors, 0,
                         LoopRates(r.plant_hz, r.inner_hz, r.outer_hz),
                         profile.score.initial_offset_m)
    target = tr.ref_position_m[-1, :2]
    start = tr.ref_position_m[0, :2]
    direction = (target - start) / max(1e-9, float(np.linalg.norm(target - start)))
    overshoot = float(max(0.0, np.max((tr.position_m[:, :2] - target) @ direction)))
    f = score_trace(tr, profile)
    return overshoot, float(max(f["response_time_s"]["x"], f["response_time_s"]["y"]))


# -- the studies -------------------------------------------------------------------------------

def _study(spec: TuneSpec, controller: str, seed: int):
    import optuna

    sampler = optuna.samplers.TPESampler(seed=seed)  # constrained by Trial.set_constraint
    return optuna.create_study(study_name=f"{spec.name}-{controller}", storage=spec.storage,
                               direction="minimize", sampler=sampler, load_if_exists=True)


def optimize_worker(spec: TuneSpec, controller: str, worker: int) -> int:
    """One optimizer loop (a Dask task): trials until the study holds ``spec.trials``."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = _study(spec, controller, spec.sampler_seed + 1000 * worker)
    ranges = spec.params[controller]

    def objective(trial) -> float:
        gains = gains_table({p.key: p.value(trial.suggest_float(p.key, p.low, p.high,
                                                                  log=p.log))
                             for p in ranges})
        value, constraints, figures = evaluate_gains(spec, controller, gains)
        for k, v in constraints.items():  # <= 0: satisfied (Optuna's constrained TPE)
            trial.set_constraint(k, v)
        for k, v in figures.items():
            trial.set_user_attr(k, v)
        return value

    # every trial counts towards the budget, running ones too: parallel workers stop at it
    budget = optuna.study.MaxTrialsCallback(spec.trials, states=None)
    if len(study.trials) < spec.trials:
        study.optimize(objective, callbacks=[budget], catch=(FloatingPointError, ValueError))
    return len(study.trials)


@dataclass
class TuneResult:
    controller: str
    trials: int
    best_value: float | None
    best_params: dict[str, float]
    output: Path | None
    wall_s: float


def run_tune(spec: TuneSpec, *, client: Any = None, scheduler: str | None = None,
             workers: int | None = None) -> list[TuneResult]:
    """Tune every controller of ``spec`` (one study each) on Dask; write the gain files."""
    from dask.distributed import wait

    from offboard.lab.campaign import dask_client

    with dask_client(client, scheduler, workers) as client:
        n = len(client.scheduler_info()["workers"])
        out = []
        for controller in spec.controllers:
            t0 = time.perf_counter()
            _study(spec, controller, spec.sampler_seed)  # created once, before the workers
            wait([client.submit(optimize_worker, spec, controller, w, pure=False, retries=1)
                  for w in range(n)])
            out.append(_finish(spec, controller, time.perf_counter() - t0))
    return out


def _finish(spec: TuneSpec, controller: str, wall_s: float) -> TuneResult:
    from optuna.trial import TrialState

    study = _study(spec, controller, spec.sampler_seed)
    feasible = [t for t in study.trials if t.state == TrialState.COMPLETE and t.constraints
                and all(c <= 0.0 for c in t.constraints.values())]
    if not feasible:
        return TuneResult(controller, len(study.trials), None, {}, None, wall_s)
    best = min(feasible, key=lambda t: t.value)
    ranges = {p.key: p for p in spec.params[controller]}
    gains = gains_table({k: ranges[k].value(v) for k, v in best.params.items()})
    header = (f"{controller} gains tuned by `offboard tune {spec.path.name}` (Optuna TPE, "
              f"trial {best.number} of {len(study.trials)}):\n{spec.objective} = "
              f"{best.value:.5f} (mean over {len(spec.profiles)} profiles x seeds "
              f"{list(spec.seeds)}, {spec.duration_s or 'full'} s runs); "
              + ", ".join(f"{k} {v:.4g}" for k, v in best.user_attrs.items())
              + "\nRead by `offboard evaluate --gains`, `offboard fly --gains` and a "
              "campaign's `gains`.")
    path = write_gains(spec.output_dir / f"{controller}.toml", gains, header)
    return TuneResult(controller, len(study.trials), best.value, dict(best.params), path,
                      wall_s)


def format_results(results: Sequence[TuneResult]) -> str:
    rows = []
    for r in results:
        if r.best_value is None:
            rows.append(f"{r.controller}: {r.trials} trials, none feasible")
        else:
            rows.append(f"{r.controller}: {r.trials} trials, best {r.best_value:.5f} -> "
                        f"{r.output} ({r.wall_s:.0f} s)")
    return "\n".join(rows)
