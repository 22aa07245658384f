"""``offboard campaign SPEC.toml``: Monte Carlo studies of the closed loop, on Dask.

A campaign is profiles x regimes x controllers x seeds. A *regime* is one set of profile
overrides (any dotted profile key: ``sensors.position_noise_m``, ``wind.mean_m_s``,
``controller.aneso.k1`` ...), taken from a grid (every combination of the listed values)
or sampled (uniform random or Sobol over ranges). Each run is the ``offboard evaluate``
closed loop with its seed: the seed fixes wind and sensor errors, so every controller in
a regime meets the same disturbances (paired comparisons, ``offboard.lab.stats``).

The spec (every key checked; errors name the file and the dotted key)::

    [campaign]
    name = "noise_outliers"
    profiles = ["aggressive_circle.toml"]      # relative to the spec's folder
    controllers = ["tc_eso", "proposed"]
    seeds = 20                                 # seeds 0..19, or a list [3, 7]
    duration_s = 12.0                          # optional: truncate each run
    store = "noise_outliers.sqlite"            # optional, relative to the spec

    [grid]                                     # or [sample] below, or neither
    "sensors.velocity_noise_m_s" = [0.05, 0.1, 0.2]
    "sensors.outlier_probability" = [0.0, 0.01, 0.04]

    [sample]
    method = "sobol"                           # or "random"
    n = 16
    seed = 0
    ranges = { "sensors.position_noise_m" = [0.0, 0.05] }

Results go to an SQLite database (one row per run, table ``runs``: the run's identity,
overrides as JSON, every figure of ``offboard evaluate`` flattened, versions, host, wall
time), committed as each run finishes. A run's id is a hash of what defines it, so a
campaign started again skips what is already stored: an interrupted campaign resumes
where it stopped and never loses a finished run. A run that raised is stored in
``failures`` with its traceback and tried again the next time.

Execution is Dask distributed, used as its users use it: by default a ``LocalCluster`` of
worker processes (all cores, one thread each); ``--scheduler tcp://HOST:8786`` runs the
same campaign on a cluster (``dask scheduler`` and ``dask worker`` processes that have
this project installed). Dask was chosen over Ray because it is pure Python, starts a
local cluster in about a second with no object store or dashboard daemon to run, and
already does what a campaign needs: futures with ``retries``, rescheduling of the tasks
of a worker that dies, and ``as_completed`` to store results as they come. A killed
worker loses only the run it had; Dask runs it again elsewhere.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import platform
import socket
import sqlite3
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offboard.config.schema import ConfigError, Field, load_toml, read_table
from offboard.control.cascade import CONTROLLERS

CAMPAIGN_FIELDS = (
    Field("name", str, doc="the study's name"),
    Field("profiles", list, doc="mission profiles (paths relative to the spec)"),
    Field("controllers", list, list(CONTROLLERS), doc="controllers compared"),
    Field("duration_s", float, 0.0, 0.0, 3600.0, "s", doc="truncate runs (0: full profile)"),
    Field("store", str, "", doc="SQLite file (default: <name>.sqlite beside the spec)"),
    Field("gains", str, "", doc="a controller TOML (offboard tune's output) for every run"),
)
SAMPLE_FIELDS = (
    Field("method", str, "sobol", choices=("sobol", "random"), doc="how regimes are drawn"),
    Field("n", int, 16, 1, 100000, doc="how many regimes"),
    Field("seed", int, 0, 0, 2**31 - 1, doc="the sampler's seed"),
    Field("ranges", dict, doc="dotted profile key -> [low, high]"),
)
SECTIONS = (Field("campaign", dict), Field("grid", dict, {}), Field("sample", dict, {}))
MAX_SEEDS = 100000

# One row per run: these columns, then one REAL per flattened figure (FIGURES).
FIGURES = (
    *(f"{m}_{a}_m" for m in ("md", "rmse", "ss_md", "ss_rmse") for a in "xyz"),
    "response_time_x_s", "response_time_y_s",
    "d_f_error_rms_n", "d_f_roughness_n_s", "d_l_error_rms_rad_s2", "d_l_roughness_rad_s3",
    "motor_saturation_fraction",
)
COLUMNS = ("run_id", "campaign", "profile", "regime", "overrides", "controller", "seed",
           "duration_s", *FIGURES, "wall_s", "sim_s", "versions", "host", "finished_at")


@dataclass(frozen=True)
class RunSpec:
    """What defines one run (and so its ``run_id``)."""

    campaign: str
    profile: str  # absolute path
    regime: int  # index of the override set
    overrides: tuple[tuple[str, Any], ...]
    controller: str
    seed: int
    duration_s: float  # 0: the profile's own
    gains: str = ""  # a controller TOML merged over the defaults ("": none)

    @property
    def run_id(self) -> str:
        ident = [self.profile, self.overrides, self.controller, self.seed, self.duration_s]
        if self.gains:
            ident.append(self.gains)
        ident = json.dumps(ident, sort_keys=True, default=str)
        return hashlib.sha1(ident.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Campaign:
    name: str
    path: Path
    profiles: tuple[Path, ...]
    controllers: tuple[str, ...]
    seeds: tuple[int, ...]
    duration_s: float
    store: Path
    regimes: tuple[tuple[tuple[str, Any], ...], ...]  # each a sorted override set
    gains: str = ""

    def runs(self) -> list[RunSpec]:
        """Every run, regime-major then seed then controller (paired runs adjacent)."""
        return [RunSpec(self.name, str(p), i, regime, c, s, self.duration_s, self.gains)
                for p in self.profiles for i, regime in enumerate(self.regimes)
                for s in self.seeds for c in self.controllers]


def load_campaign(path: str | Path) -> Campaign:
    """Read and check the campaign spec at ``path`` (ConfigError naming file and key).
    Every regime's profile is loaded once here, so a bad override fails before any run."""
    from offboard.config.profile import load_profile

    path = Path(path).resolve()
    file = str(path)
    doc = read_table(load_toml(path), SECTIONS, "", file)
    table = dict(doc["campaign"]) if isinstance(doc["campaign"], Mapping) else doc["campaign"]
    seeds_value = table.pop("seeds", 20) if isinstance(table, dict) else 20  # count or list
    c = read_table(table, CAMPAIGN_FIELDS, "campaign", file)
    profiles = []
    for i, p in enumerate(c["profiles"]):
        if not isinstance(p, str):
            raise ConfigError(file, f"campaign.profiles[{i}] must be a path, got {p!r}",
                              f"campaign.profiles[{i}]")
        profiles.append((path.parent / p).resolve())
    if not profiles:
        raise ConfigError(file, "campaign.profiles is empty", "campaign.profiles")
    bad = [x for x in c["controllers"] if x not in CONTROLLERS]
    if bad or not c["controllers"]:
        raise ConfigError(file, f"campaign.controllers: unknown {bad or '(empty)'} (allowed: "
                          f"{', '.join(CONTROLLERS)})", "campaign.controllers")
    seeds = _seeds(seeds_value, file)
    if doc["grid"] and doc["sample"]:
        raise ConfigError(file, "give [grid] or [sample], not both", "sample")
    regimes = (_grid(doc["grid"], file) if doc["grid"] else
               _sample(read_table(doc["sample"], SAMPLE_FIELDS, "sample", file), file)
               if doc["sample"] else [()])
    for p in profiles:
        for regime in regimes:
            try:
                prof = load_profile(p, dict(regime))
            except ConfigError as exc:
                where = (f"[grid] regime {dict(regime)}" if doc["grid"] else
                         f"[sample] regime {dict(regime)}" if doc["sample"] else
                         f"campaign.profiles[{profiles.index(p)}]")
                raise ConfigError(file, f"{where}: {exc}", exc.key) from None
            end = c["duration_s"] or prof.duration_s
            if end <= prof.score.steady_from_s:
                raise ConfigError(file, f"campaign.duration_s = {end:g} s leaves no steady "
                                  f"state on {p.name} (its score.steady_from_s is "
                                  f"{prof.score.steady_from_s:g} s)", "campaign.duration_s")
    store = path.parent / (c["store"] or f"{c['name']}.sqlite")
    gains = ""
    if c["gains"]:
        from offboard.config.controller import load_gains

        gains = str((path.parent / c["gains"]).resolve())
        load_gains(gains)  # checked now, not on the workers
    return Campaign(c["name"], path, tuple(profiles), tuple(c["controllers"]), seeds,
                    c["duration_s"], store, tuple(regimes), gains)


def _seeds(value: Any, file: str, key: str = "campaign.seeds") -> tuple[int, ...]:
    """A seed count (0..N-1) or a list of seeds."""
    if isinstance(value, int) and not isinstance(value, bool):
        if not 1 <= value <= MAX_SEEDS:
            raise ConfigError(file, f"{key} = {value} is out of range (1 .. {MAX_SEEDS})", key)
        return tuple(range(value))
    if (isinstance(value, list) and value
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)):
        return tuple(value)
    raise ConfigError(file, f"{key} must be a count or a list of seeds >= 0, got {value!r}",
                      key)


def _grid(grid: Mapping[str, Any], file: str) -> list[tuple[tuple[str, Any], ...]]:
    keys = sorted(grid)
    for k in keys:
        if not isinstance(grid[k], list) or not grid[k]:
            raise ConfigError(file, f"grid.{k} must be a non-empty list of values",
                              f"grid.{k}")
    return [tuple(zip(keys, combo, strict=True))
            for combo in itertools.product(*(grid[k] for k in keys))]


def _sample(sample: Mapping[str, Any], file: str) -> list[tuple[tuple[str, Any], ...]]:
    ranges = sample["ranges"]
    keys = sorted(ranges)
    if not keys:
        raise ConfigError(file, "sample.ranges is empty", "sample.ranges")
    lo, hi = [], []
    for k in keys:
        r = ranges[k]
        if (not isinstance(r, list) or len(r) != 2
                or not all(isinstance(x, int | float) for x in r) or not r[0] <= r[1]):
            raise ConfigError(file, f"sample.ranges.{k} must be [low, high] with low <= high, "
                              f"got {r!r}", f"sample.ranges.{k}")
        lo.append(float(r[0]))
        hi.append(float(r[1]))
    n, dims = sample["n"], len(keys)
    if sample["method"] == "sobol":
        from scipy.stats import qmc

        unit = qmc.Sobol(dims, scramble=True, seed=sample["seed"]).random(n)
    else:
        unit = np.random.default_rng(sample["seed"]).random((n, dims))
    points = np.asarray(lo) + unit * (np.asarray(hi) - np.asarray(lo))
    return [tuple((k, float(v)) for k, v in zip(keys, row, strict=True)) for row in points]


# -- one run (on a worker) -------------------------------------------------------------------

def run_one(spec: RunSpec, gains: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Fly ``spec`` in the lockstep closed loop and return its row (worker side);
    ``gains``: controller tables merged over the spec's (``offboard tune``'s trials)."""
    import offboard
    from offboard.config.controller import profile_controller_config
    from offboard.config.profile import load_profile
    from offboard.lab.evaluate import profile_vehicle, score_trace
    from sitl_plant.lockstep import LoopRates, run_closed_loop

    t0 = time.perf_counter()
    profile = load_profile(spec.profile, dict(spec.overrides))
    cfg = profile_controller_config(profile, spec.gains or None, gains)
    r = profile.rates
    trace = run_closed_loop(
        spec.controller, cfg, profile_vehicle(profile), profile.trajectory, profile.wind,
        profile.sensors, spec.seed, LoopRates(r.plant_hz, r.inner_hz, r.outer_hz),
        profile.score.initial_offset_m, duration_s=spec.duration_s or None)
    figures = flatten(score_trace(trace, profile))
    return {
        "run_id": spec.run_id, "campaign": spec.campaign, "profile": profile.name,
        "regime": spec.regime, "overrides": json.dumps(dict(spec.overrides), sort_keys=True),
        "controller": spec.controller, "seed": spec.seed, "duration_s": spec.duration_s,
        **figures, "wall_s": time.perf_counter() - t0, "sim_s": float(trace.t_s[-1]),
        "versions": json.dumps({"offboard": offboard.__version__, "numpy": np.__version__,
                                "python": platform.python_version()}),
        "host": socket.gethostname(), "finished_at": time.time(),
    }


def flatten(figures: Mapping[str, Any]) -> dict[str, float | None]:
    """``score_trace``'s nested figures as the flat FIGURES columns."""
    out: dict[str, float | None] = {}
    for name in ("md", "rmse", "ss_md", "ss_rmse"):
        for a in "xyz":
            out[f"{name}_{a}_m"] = figures[f"{name}_m"][a]
    out["response_time_x_s"] = figures["response_time_s"]["x"]
    out["response_time_y_s"] = figures["response_time_s"]["y"]
    for key in FIGURES[-5:]:
        out[key] = figures[key]
    return out


# -- the store ---------------------------------------------------------------------------------

class ResultStore:
    """The campaign's SQLite file: ``runs`` (one row per finished run) and ``failures``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(self.path)
        self.db.execute("PRAGMA journal_mode=WAL")
        cols = ", ".join(f"{c} {_sql_type(c)}" + (" PRIMARY KEY" if c == "run_id" else "")
                         for c in COLUMNS)
        self.db.execute(f"CREATE TABLE IF NOT EXISTS runs ({cols})")
        self.db.execute("CREATE TABLE IF NOT EXISTS failures (run_id TEXT, spec TEXT, "
                        "error TEXT, at REAL)")
        self.db.commit()

    def done(self) -> set[str]:
        return {r[0] for r in self.db.execute("SELECT run_id FROM runs")}

    def add(self, row: Mapping[str, Any]) -> None:
        """Store one finished run and commit (a crash after this loses nothing)."""
        self.db.execute(f"INSERT OR REPLACE INTO runs ({', '.join(COLUMNS)}) VALUES "
                        f"({', '.join('?' * len(COLUMNS))})", [row.get(c) for c in COLUMNS])
        self.db.commit()

    def add_failure(self, spec: RunSpec, error: str) -> None:
        self.db.execute("INSERT INTO failures VALUES (?, ?, ?, ?)",
                        (spec.run_id, json.dumps(spec.__dict__, default=str), error,
                         time.time()))
        self.db.commit()

    def rows(self, campaign: str | None = None) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT * FROM runs" + (" WHERE campaign = ?" if campaign
                                                      else ""), (campaign,) if campaign else ())
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur]

    def close(self) -> None:
        self.db.close()


def _sql_type(column: str) -> str:
    if column in ("regime", "seed"):
        return "INTEGER"
    if column in FIGURES or column in ("duration_s", "wall_s", "sim_s", "finished_at"):
        return "REAL"
    return "TEXT"


# -- running it ----------------------------------------------------------------------------------

@dataclass
class CampaignResult:
    total: int
    skipped: int  # already in the store
    done: int
    failed: int
    wall_s: float
    workers: int

    @property
    def runs_per_s(self) -> float:
        return self.done / self.wall_s if self.wall_s > 0 else 0.0


def run_campaign(campaign: Campaign, *, scheduler: str | None = None,
                 workers: int | None = None, client: Any = None,
                 progress: Callable[[int, int, float], None] | None = None,
                 retries: int = 2) -> CampaignResult:
    """Run every run of ``campaign`` not yet in its store, on Dask.

    ``client``: an existing ``dask.distributed.Client``; else ``scheduler`` (an address)
    or a new LocalCluster of ``workers`` processes (default all cores). ``progress(done,
    todo, elapsed_s)`` after each stored run.
    """
    from dask.distributed import as_completed

    store = ResultStore(campaign.store)
    t0 = time.perf_counter()
    try:
        done = store.done()
        specs = campaign.runs()
        todo = [s for s in specs if s.run_id not in done]
        with dask_client(client, scheduler, workers) as client:
            n_workers = len(client.scheduler_info()["workers"])
            futures = {client.submit(run_one, s, key=f"run-{s.run_id}", retries=retries,
                                     pure=False): s for s in todo}
            finished = failed = 0
            for fut in as_completed(futures):
                spec = futures[fut]
                try:
                    store.add(fut.result())
                    finished += 1
                except Exception as exc:  # the run raised, or its worker died every retry
                    store.add_failure(spec, "".join(traceback.format_exception(exc)))
                    failed += 1
                if progress is not None:
                    progress(finished + failed, len(todo), time.perf_counter() - t0)
        return CampaignResult(len(specs), len(specs) - len(todo), finished, failed,
                              time.perf_counter() - t0, n_workers)
    finally:
        store.close()


@contextlib.contextmanager
def dask_client(client: Any = None, scheduler: str | None = None,
                workers: int | None = None) -> Iterator[Any]:
    """The Dask client to run on: ``client`` as given (left open), else a client of the
    scheduler at address ``scheduler``, else a new LocalCluster of ``workers`` processes
    (one thread each; default all cores). What is made here is closed on exit."""
    from dask.distributed import Client, LocalCluster

    if client is not None:
        yield client
    elif scheduler is not None:
        with Client(scheduler) as own:
            yield own
    else:
        with LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                          processes=True, dashboard_address=":0") as cluster, \
                Client(cluster) as own:
            yield own


def terminal_progress(stream=sys.stderr) -> Callable[[int, int, float], None]:
    """Runs done, rate and ETA: one updated line on a terminal, else a line per 10 %."""
    live = stream.isatty()

    def show(done: int, todo: int, elapsed_s: float) -> None:
        if not live and done != todo and done % max(1, todo // 10):
            return
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
        eta = (todo - done) / rate if rate > 0 else math.inf
        text = f"{done}/{todo} runs  {rate:5.2f} runs/s  ETA {eta:6.0f} s"
        if live:
            print("\r" + text, end="\n" if done == todo else "", file=stream, flush=True)
        else:
            print(text, file=stream, flush=True)
    return show


def iter_regimes(rows: Sequence[Mapping[str, Any]]) -> Iterator[tuple[str, str, list]]:
    """(profile, overrides JSON, rows) per regime, in the store's order."""
    key = lambda r: (r["profile"], r["overrides"])  # noqa: E731
    for (profile, overrides), group in itertools.groupby(sorted(rows, key=key), key=key):
        yield profile, overrides, list(group)
