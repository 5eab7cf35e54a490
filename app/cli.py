"""The ``tetherlab`` command: ``run`` a scenario to files, ``bench`` the engine, ``serve`` the app.

Examples
--------
::

    tetherlab run --scenario paper --out runs/paper
    tetherlab run --scenario paper --out runs/heavy --density 0.3 --twin
    tetherlab bench
    tetherlab sweep --scenario paper --duration 20 --grid wind_speed_mps=0:8:5 --seeds 10 \\
        --out runs/sweep
    tetherlab serve --port 8000

``run`` writes ``telemetry.csv`` (one column per :mod:`sim_core.telemetry` signal, SI units,
angles in radians, ``nan`` for NaN), the same frames as ``telemetry.parquet`` (one float64 column
per field, its unit and meaning in the field metadata; the dashboard replays it),
``summary.json`` (:func:`sim_core.summary.summarize`, plus the flat parameters, seed and scenario
of the run) and ``report.html`` (the paper's Figs. 3-17, one self-contained file that opens
offline). A scenario that is a lesson's (:mod:`sim_core.lessons`) is flown as the live lab flies
it, with the twin, for the lesson's duration by default; its ``summary.json`` holds the lesson's
claims checked on the flight (:func:`sim_core.summary.summarize_lesson`, the lab's summary).

Errors in the arguments exit with status 2 and a one-line message naming the option; a missing
web server (``serve``) or an unwritable output directory exits with status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn, TextIO

import numpy as np

from sim_core import PlackettRLS, SimConfig, Simulation, lessons, scenarios
from sim_core.params import SPEC, apply_changes, flat_params
from sim_core.summary import summarize, summarize_lesson

log = logging.getLogger(__name__)

PROG = "tetherlab"
#: Longest run accepted: an hour at 50 Hz is 180 000 frames, under 200 MB in memory with the twin.
MAX_DURATION_S: float = 3600.0

#: Short spellings kept for scripts written before every parameter had its own option
#: (option -> flat parameter name). Every flat parameter also has ``--<name-with-dashes>``.
ALIASES: dict[str, str] = {
    "--density": "tether_density_kg_per_m",
    "--wind-speed": "wind_speed_mps",
    "--wind-dir-deg": "wind_dir_deg",
}


def option_of(name: str) -> str:
    """The command-line option of a flat parameter: ``--`` and the name with dashes."""
    return "--" + name.replace("_", "-")


def _dest(name: str) -> str:
    return "param_" + name


# --------------------------------------------------------------------------------------------
# argument parsing
# --------------------------------------------------------------------------------------------


def _positive_float(limit: float) -> Callable[[str], float]:
    """An argparse ``type``: a finite float in (0, limit]."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or not 0.0 < value <= limit:
            raise argparse.ArgumentTypeError(f"must be > 0 and <= {limit:g}, got {text}")
        return value

    return parse


def _int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo} and {hi}, got {value}")
        return value

    return parse


def add_parameter_options(parser: argparse.ArgumentParser) -> None:
    """One option per flat parameter, from its declaration in :data:`sim_core.params.SPEC`.

    Values are given in SI units, as in the API; ranges are checked by the one validator
    (:func:`sim_core.params.apply_changes`), whose message is then reported under the option.
    Options left unset keep the scenario's values.
    """
    group = parser.add_argument_group(
        "parameters", "every flat parameter, SI units (declared once in sim_core.params)")
    for spec in SPEC.values():
        options = [option_of(spec.name)]
        options += [alias for alias, name in ALIASES.items() if name == spec.name]
        unit = f" [{spec.unit}]" if spec.unit else ""
        if spec.kind == "choice":
            group.add_argument(*options, dest=_dest(spec.name), choices=spec.choices,
                               help=f"{spec.help}{unit}")
        elif spec.kind == "boolean":
            group.add_argument(*options, dest=_dest(spec.name),
                               action=argparse.BooleanOptionalAction, default=None,
                               help=f"{spec.help}")
        else:
            group.add_argument(*options, dest=_dest(spec.name),
                               type=int if spec.kind == "integer" else float,
                               metavar=re.sub(r"[^A-Z0-9]+", "_", spec.unit.upper()
                                              .replace("/", "_PER_")).strip("_") or "X",
                               help=f"{spec.help}{unit}, {spec.lo:g} to {spec.hi:g}")
    group.add_argument("--wind-dir-deg", dest=_dest("wind_dir_deg"), type=float, metavar="DEG",
                       help="the wind direction in degrees (instead of --wind-dir-rad)")


def parameter_changes(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    """The flat changes the options ask for, and how each was spelled (for messages)."""
    changes: dict[str, Any] = {}
    given: list[str] = []
    for name in [*SPEC, "wind_dir_deg"]:
        value = getattr(args, _dest(name), None)
        if value is not None:
            changes[name] = value
            given.append(f"{option_of(name)} {value}")
    return changes, given


def build_parser() -> argparse.ArgumentParser:
    """The ``tetherlab`` argument parser with its ``run``, ``bench`` and ``serve`` commands.

    Returns
    -------
    argparse.ArgumentParser
        The parser; ``args.handler`` is the function that runs the chosen command.
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Simulation, Plackett RLS identification and adaptive PID-A control of a "
                    "tethered, mass-varying quad-rotor.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run", help="simulate a scenario and write telemetry.csv/.parquet, summary.json, "
                    "report.html",
        description="Simulate a scenario and write DIR/telemetry.csv, DIR/telemetry.parquet, "
                    "DIR/summary.json and DIR/report.html. Options left unset keep the "
                    "scenario's values; a lesson's scenario flies with the twin (--no-twin: "
                    "without) for the lesson's duration, and its summary holds the lesson's "
                    "claims.",
    )
    run.add_argument("--scenario", default="paper", choices=scenarios.NAMES,
                     help="named preset (default: paper)")
    run.add_argument("--out", required=True, type=Path, metavar="DIR",
                     help="output directory (created if missing)")
    run.add_argument("--duration", type=_positive_float(MAX_DURATION_S), metavar="S",
                     help="simulated seconds (default: the lesson's or the scenario's, 80 s "
                          "for paper)")
    add_parameter_options(run)
    run.add_argument("--fixed-gain", action="store_true",
                     help="disable the adaptation: M stays at its nominal 2 kg value "
                          "(the same as --no-adaptive)")
    run.add_argument("--seed", type=_int_in(0, 2**63 - 1), default=0, metavar="N",
                     help="random seed of noise and turbulence (default: 0)")
    run.set_defaults(handler=cmd_run)

    bench = sub.add_parser(
        "bench", help="measure the engine's speed",
        description="Measure real-time factors (simulated seconds per wall-clock second, best of "
                    "several repeats, in-process) and the cost of one Plackett RLS update. For "
                    "numbers comparable between machines run it single-threaded: "
                    "OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 tetherlab bench",
    )
    bench.add_argument("--seconds", type=_positive_float(MAX_DURATION_S), default=65.0,
                       metavar="S", help="simulated seconds per timed run (default: 65)")
    bench.add_argument("--repeats", type=_int_in(1, 100), default=3, metavar="N",
                       help="timed repeats; the best is reported (default: 3)")
    bench.add_argument("--calls", type=_int_in(1, 10**7), default=20000, metavar="N",
                       help="updates per timed estimator loop (default: 20000)")
    bench.add_argument("--batch", action="store_true",
                       help="measure the batch engine instead: flight-s per second at N = 1, "
                            "100, 1000, 10000 and the peak memory of a 10,000-flight batch")
    bench.set_defaults(handler=cmd_bench)

    add_sweep_parser(sub)

    serve = sub.add_parser(
        "serve", help="start the web dashboard",
        description="Start the live web dashboard (app.server), with the 3D view under /viser/. "
                    "On a host other than loopback, control needs a token: TETHERLAB_TOKEN, or "
                    "one generated and printed at start (send it as 'Authorization: Bearer', "
                    "'X-Tetherlab-Token', or open the page once with ?token=...); clients "
                    "without it are read-only viewers. TETHERLAB_TOKEN set on loopback is "
                    "required too. Other settings: TETHERLAB_ALLOWED_ORIGINS (comma-separated "
                    "extra browser origins), TETHERLAB_VISER=0 (no 3D view).")
    serve.add_argument("--host", default="127.0.0.1",
                       help="interface to bind (default: 127.0.0.1; anything else needs a token)")
    serve.add_argument("--port", type=_int_in(0, 65535), default=8000,
                       help="TCP port (default: 8000)")
    serve.add_argument("--autostart", action="store_true",
                       help="fly at once (TETHERLAB_AUTOSTART=1); by default the lab waits at "
                            "t = 0, paused, with the default lesson loaded")
    serve.set_defaults(handler=cmd_serve)
    return parser


def _fail(message: str, status: int = 2) -> NoReturn:
    """Print ``tetherlab: error: message`` on stderr and exit with ``status``."""
    print(f"{PROG}: error: {message}", file=sys.stderr)
    raise SystemExit(status)


def _option_error(exc: ValueError, given: Sequence[str]) -> str:
    """Turn ``apply_changes``'s ``"name: reason"`` into a message naming the command-line option."""
    text = str(exc)
    name, sep, reason = text.partition(": ")
    if sep and (name in SPEC or name == "wind_dir_deg"):
        options = [option_of(name)] + [a for a, n in ALIASES.items() if n == name]
        return f"{' / '.join(options)}: {reason}"
    # A cross-field check (e.g. the motors cannot hover the heavier tether): say what was asked.
    context = f" (with {' '.join(given)})" if given else ""
    return f"invalid configuration{context}: {text}"


# --------------------------------------------------------------------------------------------
# run
# --------------------------------------------------------------------------------------------


def _output_dir(out: Path) -> Path:
    """``--out``, created if missing; exit 2 if it is a file, 1 if it cannot be created."""
    if out.exists() and not out.is_dir():
        _fail(f"--out: {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _fail(f"--out: cannot create {out}: {exc.strerror or exc}", status=1)
    return out


class ProgressBar:
    """A plain text progress bar on a terminal stream; silent when the stream is not a TTY.

    Parameters
    ----------
    total : float
        The value that means 100 %.
    stream : TextIO
        Where to draw (stderr by default).
    width : int
        Bar width in characters.
    """

    def __init__(self, total: float, stream: TextIO | None = None, width: int = 40) -> None:
        self.total = total
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = bool(isatty and isatty())

    def update(self, done: float, label: str = "") -> None:
        """Redraw the bar at ``done`` out of ``total``."""
        if not self.enabled:
            return
        frac = min(max(done / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        filled = round(frac * self.width)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {frac * 100:3.0f}% {label}")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def simulate(config: SimConfig, n_steps: int, *, seed: int = 0,
             progress: ProgressBar | None = None) -> tuple[tuple[str, ...], np.ndarray]:
    """Run ``n_steps`` steps of a fresh simulation in chunks, updating ``progress``.

    Parameters
    ----------
    config : SimConfig
        The configuration to fly.
    n_steps : int
        Number of frames to record.
    seed : int, optional
        Random seed.
    progress : ProgressBar, optional
        Updated after every chunk with the number of frames done (its total: ``n_steps``).

    Returns
    -------
    names : tuple of str
        Column names, in order.
    data : numpy.ndarray
        Frames, shape ``(n_steps, len(names))``.
    """
    sim = Simulation(config, seed=seed)
    chunk = max(50, n_steps // 100)
    parts: list[np.ndarray] = []
    done = 0
    while done < n_steps:
        k = min(chunk, n_steps - done)
        parts.append(sim.run(k))
        done += k
        if progress is not None:
            progress.update(done, f"{sim.t_s:.1f} s simulated")
    if progress is not None:
        progress.close()
    names = tuple(sim.field_names)
    data = np.concatenate(parts) if parts else np.empty((0, len(names)))
    return names, data


def write_csv(path: Path, names: Sequence[str], data: np.ndarray) -> None:
    """Write telemetry as CSV: a header of field names, values at ``repr`` precision, ``nan``.

    Parameters
    ----------
    path : pathlib.Path
        Destination file.
    names : Sequence[str]
        Column names (the header).
    data : numpy.ndarray
        Frames, shape ``(n_rows, len(names))``.
    """
    with path.open("w", encoding="utf-8", newline="\n") as fh:
        fh.write(",".join(names) + "\n")
        for row in data.tolist():
            fh.write(",".join(map(repr, row)) + "\n")


def cmd_run(args: argparse.Namespace) -> int:
    """The ``run`` command: simulate, then write telemetry.csv, summary.json and report.html."""
    changes, given = parameter_changes(args)
    if args.fixed_gain:
        changes["adaptive"] = False
        given.append("--fixed-gain")
    lesson = lessons.for_preset(args.scenario)
    if lesson is not None:
        changes.setdefault("twin", True)  # as the lab flies it: the claims read the twin too
    try:
        config = apply_changes(scenarios.get(args.scenario), changes)
    except ValueError as exc:
        _fail(_option_error(exc, given))

    duration = (args.duration if args.duration is not None
                else lesson.duration_s if lesson is not None
                else scenarios.DEFAULT_DURATION_S[args.scenario])
    n_steps = max(1, round(duration / config.sample_time_s))
    out: Path = _output_dir(args.out)

    # Imported here: plotly is only needed once there is something to plot.
    from app.report import write_report

    wall0 = time.perf_counter()
    names, data = simulate(config, n_steps, seed=args.seed,
                           progress=ProgressBar(n_steps))
    wall = time.perf_counter() - wall0
    columns = {name: data[:, i] for i, name in enumerate(names)}
    # Claims on a flight without the twin (--no-twin) could not all be measured: then the plain
    # summary.
    if lesson is not None and config.twin:
        summary = summarize_lesson(columns, config, lesson)
    else:
        summary = summarize(columns, config)
    params = flat_params(config)
    record = {**summary, "scenario": args.scenario, "seed": args.seed, "params": params}
    if "claims" in summary and lesson is not None:
        record["lesson"] = lesson.name

    paths = {name: out / name for name in ("telemetry.csv", "telemetry.parquet",
                                           "summary.json", "report.html")}
    from sim_core.recording import write_parquet  # pyarrow: imported once it is needed

    try:
        write_csv(paths["telemetry.csv"], names, data)
        write_parquet(paths["telemetry.parquet"], names, data,
                      Simulation(config, seed=args.seed).schema(),
                      run={"scenario": args.scenario, "seed": args.seed, "params": params})
        paths["summary.json"].write_text(json.dumps(record, indent=2, allow_nan=False) + "\n",
                                         encoding="utf-8")
        description: dict[str, Any] = {
            "scenario": args.scenario,
            "seed": args.seed,
            "duration_s": n_steps * config.sample_time_s,
            "frames": n_steps,
            "options": " ".join(given) or "(scenario defaults)",
            **params,
        }
        write_report(columns, summary, paths["report.html"],
                     title=f"tetherlab run: {args.scenario}, seed {args.seed}",
                     config_description=description)
    except OSError as exc:
        _fail(f"--out: cannot write to {out}: {exc.strerror or exc}", status=1)

    sim_s = n_steps * config.sample_time_s
    print(f"simulated {sim_s:g} s of '{args.scenario}' ({n_steps} frames) in {wall:.2f} s")
    print(f"telemetry: {paths['telemetry.csv']}")
    print(f"           {paths['telemetry.parquet']}")
    print(f"summary:   {paths['summary.json']}")
    print(f"report:    {paths['report.html']}")
    return 0


# --------------------------------------------------------------------------------------------
# bench
# --------------------------------------------------------------------------------------------


def time_run(config: SimConfig, seconds: float, repeats: int) -> float:
    """Best wall-clock time of ``sim.run`` over ``seconds`` simulated, across ``repeats`` runs.

    Parameters
    ----------
    config : SimConfig
        Configuration to fly; a fresh :class:`~sim_core.Simulation` (seed 0) per repeat, built
        outside the timed region.
    seconds : float
        Simulated duration of each run.
    repeats : int
        Number of timed runs.

    Returns
    -------
    float
        The fastest run's wall-clock time, seconds.
    """
    n_steps = max(1, round(seconds / config.sample_time_s))
    best = math.inf
    for _ in range(repeats):
        sim = Simulation(config, seed=0)
        t0 = time.perf_counter()
        sim.run(n_steps)
        best = min(best, time.perf_counter() - t0)
    return best


def time_rls_update(n_calls: int = 20000, repeats: int = 3) -> float:
    """Mean wall-clock time of one ``PlackettRLS(4).update(x, y)`` call, best of ``repeats``.

    The regressors are drawn beforehand from a noisy second-order ARX model, so the estimator sees
    data like a channel's.

    Returns
    -------
    float
        Seconds per call.
    """
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(n_calls, 4))
    ys = xs @ np.array([2.0, -1.0, 2e-4, 2e-4]) + 1e-3 * rng.normal(size=n_calls)
    best = math.inf
    for _ in range(repeats):
        est = PlackettRLS(4)
        update = est.update
        t0 = time.perf_counter()
        for x, y in zip(xs, ys, strict=True):
            update(x, float(y))
        best = min(best, (time.perf_counter() - t0) / n_calls)
    return best


def time_estimators(n_calls: int = 5000, repeats: int = 3) -> dict[str, float]:
    """Seconds per update of every estimator of the family, four channels along the leading axis.

    Each is the function the simulation calls (with its settings from the default parameters),
    fed a noisy double-integrator ARX sample per channel.
    """
    from dataclasses import replace

    from sim_core.estimator import estimator_update, window_buffer
    from sim_core.params import ESTIMATORS, EstimatorParams

    rng = np.random.default_rng(0)
    X = rng.normal(size=(n_calls, 4, 4))
    Y = (X @ np.array([2.0, -1.0, 1.0, 1.0])) + 1e-3 * rng.normal(size=(n_calls, 4))
    active = np.ones(4, dtype=bool)
    kalman_Q, kalman_R, prior = np.full(4, 1e-6), np.full(4, 1e-4), np.zeros((4, 4))

    def method(kind: str) -> Callable[..., Any]:
        est = replace(EstimatorParams(), estimator=kind)
        state = {"window": window_buffer(4, 4, est.window_length)}

        def update(th: np.ndarray, P: np.ndarray, x: np.ndarray, y: np.ndarray,
                   a: np.ndarray) -> Any:
            step, window = estimator_update(est, th, P, x, y, a, kalman_Q=kalman_Q,
                                            kalman_R=kalman_R, window=state["window"],
                                            theta_prior=prior)
            state["window"] = window
            return step

        return update

    methods = {kind: method(kind) for kind in ESTIMATORS}
    out: dict[str, float] = {}
    for name, step in methods.items():
        best = math.inf
        for _ in range(repeats):
            theta, P = np.zeros((4, 4)), np.stack([100.0 * np.eye(4)] * 4)
            t0 = time.perf_counter()
            for k in range(n_calls):
                r = step(theta, P, X[k], Y[k], active)
                theta, P = r.theta, r.P
            best = min(best, (time.perf_counter() - t0) / n_calls)
        out[name] = best
    return out


def cmd_bench(args: argparse.Namespace) -> int:
    """The ``bench`` command: real-time factors of two scenarios and the RLS update cost."""
    if args.batch:
        from .bench_batch import run as run_batch_bench

        run_batch_bench(lambda line: print(line, flush=True))
        return 0
    if not any(os.environ.get(v) == "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")):
        print("note: BLAS may be multi-threaded; for comparable numbers run with "
              "OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1", file=sys.stderr)
    seconds, repeats = args.seconds, args.repeats
    cases = [
        ("paper", scenarios.get("paper"), ""),
        ("paper", apply_changes(scenarios.get("paper"), {"twin": True}), ", with the fixed twin"),
        ("nonlinear-climb",
         apply_changes(scenarios.get("nonlinear-climb"), {"turbulence": "moderate"}),
         ", moderate turbulence"),
    ]
    for name, config, extra in cases:
        wall = time_run(config, seconds, repeats)
        print(f"{name} ({config.plant}{extra}) {seconds:g} s: {seconds / wall:,.0f}x real time "
              f"({wall * 1e3:.1f} ms, best of {repeats})", flush=True)
    n_calls = args.calls
    per_call = time_rls_update(n_calls, repeats)
    print(f"PlackettRLS(4).update: {per_call * 1e6:.2f} us per call (mean of {n_calls})")
    for name, seconds_per in time_estimators(max(1, n_calls // 4), repeats).items():
        print(f"estimator {name}: {seconds_per * 1e6:.1f} us per update of 4 channels "
              f"({seconds_per * 1e6 / 4:.1f} us per channel)")
    return 0


# --------------------------------------------------------------------------------------------
# sweep
# --------------------------------------------------------------------------------------------


def add_sweep_parser(sub: Any) -> None:
    """The ``sweep`` command's options (the syntax is fixed: scripts call it)."""
    sweep = sub.add_parser(
        "sweep", help="fly a grid of parameters times seeds, adaptive and fixed gain",
        description="Fly every combination of the --grid values with seeds 0..K-1, adaptive and "
                    "fixed gain on identical disturbances, and write DIR/results.parquet (one row "
                    "per combination, seed and control), DIR/sweep.json and DIR/report.html "
                    "(robustness maps). Any flat parameter may be a --grid or a --set "
                    "(see 'tetherlab run --help' for the names).",
    )
    sweep.add_argument("--scenario", default="paper", metavar="NAME",
                       help=f"named preset (default: paper; one of {', '.join(scenarios.NAMES)})")
    sweep.add_argument("--duration", metavar="S",
                       help="simulated seconds per flight (default: the scenario's)")
    sweep.add_argument("--grid", action="append", default=[], metavar="NAME=VALUES",
                       help="a swept parameter: NAME=v1,v2,... or NAME=start:stop:count")
    sweep.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                       help="a fixed change to the scenario")
    sweep.add_argument("--seeds", default="1", metavar="K", help="fly seeds 0..K-1 (default: 1)")
    sweep.add_argument("--out", required=True, type=Path, metavar="DIR",
                       help="output directory (created if missing)")
    sweep.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run the chunks on this Dask distributed scheduler instead of the "
                            "local cores")
    sweep.add_argument("--keep-traces", default="0", metavar="K",
                       help="keep K down-sampled flights (DIR/traces.npz) for plotting")
    sweep.add_argument("--workers", default=None, metavar="N",
                       help="local processes (default: every core)")
    sweep.add_argument("--chunk-flights", default=None, metavar="N",
                       help="flights per chunk, the unit of work (default: from the sweep's "
                            "size, 16 to 250); the same chunks give the same numbers locally "
                            "and on Dask")
    sweep.set_defaults(handler=cmd_sweep)


def _count(option: str, text: str | None, lo: int, hi: int) -> int | None:
    """An integer option of ``sweep``, or exit 2 naming it (the text is not repeated)."""
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        _fail(f"{option}: must be an integer")
    if not lo <= value <= hi:
        _fail(f"{option}: must be between {lo} and {hi}")
    return value


class SweepProgress:
    """Flights done, flight-seconds per wall second and time left, on a terminal's bar."""

    def __init__(self, total: int, duration_s: float, stream: TextIO | None = None) -> None:
        self.bar = ProgressBar(total, stream)
        self.duration_s = duration_s
        self.t0 = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        """Redraw after a chunk."""
        wall = max(time.perf_counter() - self.t0, 1e-9)
        rate = done / wall
        left = (total - done) / rate if rate > 0 else math.inf
        self.bar.update(done, f"{done}/{total} flights, {rate * self.duration_s:,.0f} flight-s/s, "
                              f"{left:.0f} s left ")

    def close(self) -> None:
        """End the bar's line."""
        self.bar.close()


def cmd_sweep(args: argparse.Namespace) -> int:
    """The ``sweep`` command: fly the grid, then write results.parquet, sweep.json, report.html."""
    from sim_core import sweep

    duration: float | None = None
    if args.duration is not None:
        try:
            duration = float(args.duration)
        except ValueError:
            _fail("--duration: must be a number")
        if not math.isfinite(duration) or not 0.0 < duration <= MAX_DURATION_S:
            _fail(f"--duration: must be > 0 and <= {MAX_DURATION_S:g}")
    seeds = _count("--seeds", args.seeds, 1, sweep.MAX_SEEDS)
    keep = _count("--keep-traces", args.keep_traces, 0, 10_000)
    workers = _count("--workers", args.workers, 1, 1024)
    chunk = _count("--chunk-flights", args.chunk_flights, 1, 1_000_000)
    try:
        spec = sweep.spec_from_cli(scenario=args.scenario, duration_s=duration, grids=args.grid,
                                   sets=args.set, seeds=seeds or 1, keep_traces=keep or 0,
                                   chunk_flights=chunk)
    except ValueError as exc:
        _fail(str(exc))
    if args.scheduler is not None and not sweep.SCHEDULER_PATTERN.fullmatch(args.scheduler):
        _fail("--scheduler: must be an address like tcp://HOST:PORT")
    out: Path = _output_dir(args.out)

    progress = SweepProgress(spec.n_flights, spec.duration_s)
    try:
        results, wall, executor = sweep.run(spec, scheduler=args.scheduler, workers=workers,
                                            progress=progress)
    except OSError as exc:
        if not args.scheduler:
            raise
        # Not distributed's message: it repeats the address.
        _fail(f"--scheduler: cannot reach the Dask scheduler ({type(exc).__name__})", status=1)
    finally:
        progress.close()

    from app.sweep_report import write_sweep_report  # plotly: only once there is a map to draw

    command = " ".join(["tetherlab sweep", f"--scenario {spec.scenario}",
                        f"--duration {spec.duration_s:g}", *(f"--grid {g}" for g in args.grid),
                        *(f"--set {s}" for s in args.set), f"--seeds {spec.seeds}"])
    try:
        paths = sweep.write_outputs(out, spec, results, wall_s=wall, executor=executor,
                                    extra={"command": command})
        paths["report"] = out / "report.html"
        write_sweep_report(results.table(), spec, paths["report"], title=command,
                           traces=results.kept_traces())
    except OSError as exc:
        _fail(f"--out: cannot write to {out}: {exc.strerror or exc}", status=1)
    flight_s = spec.n_flights * spec.duration_s
    print(f"flew {spec.n_flights} flights of {spec.duration_s:g} s (adaptive and fixed) in "
          f"{wall:.2f} s: {flight_s / wall:,.0f} flight-s/s ({executor})")
    for name, path in paths.items():
        print(f"{name + ':':9s}{path}")
    return 0


# --------------------------------------------------------------------------------------------
# serve
# --------------------------------------------------------------------------------------------


def cmd_serve(args: argparse.Namespace) -> int:
    """The ``serve`` command: start ``app.server`` (imported only now: it needs the web stack)."""
    try:
        from app.server import serve
    except ModuleNotFoundError as exc:
        if exc.name == "app.server":
            _fail("the web server is not available in this installation (no app.server module)",
                  status=1)
        _fail(f"cannot start the web server: missing module {exc.name!r} ({exc})", status=1)
    except ImportError as exc:
        _fail(f"cannot start the web server: {exc}", status=1)
    if args.autostart:  # read by the server's settings, as every TETHERLAB_* is
        os.environ["TETHERLAB_AUTOSTART"] = "1"
    # uvicorn has already shut down gracefully when it re-raises the signal it caught: Ctrl-C is
    # how a lab server is meant to stop, so it exits quietly with status 0.
    with contextlib.suppress(KeyboardInterrupt):
        serve(args.host, args.port)
    return 0


# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tetherlab`` console script.

    Parameters
    ----------
    argv : Sequence[str], optional
        Arguments without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        Exit status 0 on success. Failures raise :class:`SystemExit`: status 2 for bad arguments
        (named in a one-line message on stderr), 1 for other errors.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    handler: Callable[[argparse.Namespace], int] = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
