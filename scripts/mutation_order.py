"""pytest plugin for mutation runs (``-p scripts.mutation_order``, set in ``[tool.mutmut]``).

What a mutant costs is what decides whether a full run fits the CI limit (90 min on 2 cores): a
surviving mutant runs every test mutmut chose for it, a killed one runs until the first failure.

* Deselects the tests that exercise the code in another process (the session's real servers
  ``live_server`` / ``secured_server`` / ``classroom``, the modules that start their own, and the
  few tests that spawn a server or an interpreter): mutmut maps mutants to tests by the calls it
  records *in the test process*, so those tests are never chosen for a mutant; they would only
  lengthen the stats and clean runs, and make them flaky on a loaded machine. Their in-process
  counterparts (``tests/app/test_api.py``, ``tests/app/test_deps.py``, ``tests/app/test_middleware.py``)
  stay.
* Deselects the slow tests (``TOO_LONG_*``, and any marked ``slow``) and the modules of code
  outside the scope (``OUT_OF_SCOPE_MODULES``); ``make test`` still runs them all.
* An engine mutant (``sim_core.*``) is judged by the engine's tests (``tests/sim_core``) only:
  the app's tests fly the same engine more slowly and would only lengthen every survivor.
* Orders the rest so a killed mutant costs little: mutmut stops at the first failure (``-x``), so
  the engine's tests run first, then the app's, each group in mutmut's order (fastest first).
* In the fork server's collection (mutmut's warm-up) it flies every estimator once, so numba's
  compiled code is inherited by each mutant's process instead of compiled (or read from the
  cache, seconds) again in each; and every session freezes the imported heap
  (:func:`gc.freeze`) so the collector does not walk it.

A plain ``pytest`` run never loads this module.
"""

from __future__ import annotations

import gc
import logging
import os
from typing import Any

log = logging.getLogger(__name__)

#: Fixtures that start a real server in a subprocess.
OUT_OF_PROCESS_FIXTURES = frozenset({"live_server", "secured_server", "classroom"})
#: Tests that start a subprocess themselves (by name, wherever they live), or count frames per
#: wall-clock second (they fail on a machine busy running mutants, whatever the code).
OUT_OF_PROCESS_TESTS = frozenset({
    "test_view_gets_newest_frame_per_tick_and_every_change",
    "test_exposed_host_generates_and_prints_a_token",
    "test_importing_sim_core_loads_no_web_framework",
    "test_cli_module_is_runnable",
    "test_cli_module_does_not_import_the_web_stack",
    "test_bench_reports_each_figure_with_units",
})


def _rank(nodeid: str) -> int:
    path = nodeid.split("::", 1)[0]
    return 0 if "tests/sim_core/" in path else 1


#: Test modules too long to run once per mutant: the one-hour session (a mutant of the simulation
#: selects it and times out) and the lessons, each flying 20-60 s of a scenario (8 tests, about 22 s
#: of the 36 s a surviving engine mutant would cost). The short per-module tests hold the same
#: properties at a fraction of the time; ``make test`` still runs them all.
TOO_LONG_MODULES = frozenset({"test_long_session.py", "test_lessons.py"})
#: Test modules of code outside the mutation scope: the parameter sweeps (sim_core/batch.py and
#: sim_core/sweep.py: chunks in worker processes or on Dask workers, which mutmut cannot attribute)
#: and the 3D view. They also fly Simulation, which the engine's own tests cover in a fraction of
#: the time.
OUT_OF_SCOPE_MODULES = frozenset({"test_sweep.py", "test_sweep_cli.py", "test_sweep_dask.py",
                                  "test_batch.py", "test_bench_batch.py", "test_view_camera.py",
                                  "test_view3d.py", "test_view_feed.py", "test_view_live.py",
                                  "test_hub.py", "test_pacer.py", "test_history.py",
                                  "test_cli_report.py"})
#: Property tests of the API (hypothesis, 150-200 examples each, each building an app and
#: flying it): a minute per mutant under the trampolines; ``test_schemas.py`` and
#: ``test_control.py`` check the same refusals case by case.
TOO_LONG_MODULES = TOO_LONG_MODULES | {"test_fuzz.py"}
#: Test modules whose every test runs the code in a server process of its own.
OUT_OF_PROCESS_MODULES = frozenset({"test_serve_signal.py", "test_sweeps_api.py",
                                    "test_live_server.py"})
#: Single tests too long to run once per mutant (seconds each, under the trampolines several times
#: that): the million-update RLS run; the 18 poor-excitation runs of 20 000 updates per estimator
#: (22 s, held by ``test_plackett_rls.py``'s collinear-data bounds and the estimators' tests);
#: the real-time pacing check (it measures wall-clock time, which a loaded machine breaks) and the
#: report of a long run.
TOO_LONG_TESTS = frozenset({
    "test_plackett_rls_tracks_a_jump_and_stays_positive_definite_for_a_million_updates",
    "test_every_estimator_keeps_p_positive_definite_and_bounded_under_poor_excitation",
    "test_the_loop_keeps_real_time_at_x1",
    "test_report_of_a_long_run_stays_small",
    "test_stalled_uploads_and_trickled_headers_are_closed",
})


def _out_of_process(item: Any) -> bool:
    name = getattr(item, "originalname", None) or item.name.split("[", 1)[0]
    module = item.nodeid.split("::", 1)[0].rsplit("/", 1)[-1]
    if module in TOO_LONG_MODULES | OUT_OF_SCOPE_MODULES | OUT_OF_PROCESS_MODULES:
        return True
    if name in TOO_LONG_TESTS:
        return True
    if item.get_closest_marker("slow") is not None:
        return True
    fixtures = set(getattr(item, "fixturenames", ()))
    return name in OUT_OF_PROCESS_TESTS or bool(fixtures & OUT_OF_PROCESS_FIXTURES)


#: Values of ``MUTANT_UNDER_TEST`` that are mutmut's own phases, not a mutant.
_PHASES = frozenset({"", "stats", "fail", "list_all_tests", "mutant_generation"})


def _mutant() -> str | None:
    """The mutant this session judges (mutmut sets ``MUTANT_UNDER_TEST`` before each), or None."""
    name = os.environ.get("MUTANT_UNDER_TEST", "")
    return None if name in _PHASES else name


def _warm_up_engine() -> None:
    """Fly every estimator, model structure and plant for a few steps.

    The estimators are numba functions compiled on first call (or read from numba's cache): a
    few seconds, which every mutant's process would pay again. Run in the fork server's
    collection, the compiled code is inherited by every mutant's process instead.
    """
    from sim_core import PlackettRLS, SimConfig, Simulation
    from sim_core.params import CHOICES, apply_changes

    for estimator in CHOICES["estimator"]:
        for structure in CHOICES["model_structure"]:
            for plant in CHOICES["plant"]:
                cfg = apply_changes(SimConfig(), {"estimator": estimator, "plant": plant,
                                                  "model_structure": structure})
                Simulation(cfg, seed=0).run(3)
    rls = PlackettRLS(4)
    rls.update([1.0, 0.5, 0.25, 0.125], 1.0)


def pytest_collection_finish(session: Any) -> None:
    if session.config.option.collectonly and os.environ.get("MUTANT_UNDER_TEST", "") == "":
        try:
            _warm_up_engine()
        except Exception:  # a warm-up that fails only costs time; the tests will say what broke
            log.exception("engine warm-up failed")


def pytest_configure(config: Any) -> None:
    """Move everything imported so far out of the garbage collector's reach.

    Each mutant's pytest session runs in a process forked from a server that imported the whole
    suite (numpy, scipy, the web stack, every test module): a full collection walks all of it, about
    0.3 s each time, several times a session. The frozen objects live as long as the process,
    which is one mutant's session, so nothing is leaked beyond it.
    """
    gc.freeze()


def _outside_the_mutants_suite(item: Any) -> bool:
    """An engine mutant (``sim_core.*``) is judged by the engine's tests only."""
    mutant = _mutant()
    return (mutant is not None and mutant.startswith("sim_core.")
            and "tests/sim_core/" not in item.nodeid)


def pytest_collection_modifyitems(session: Any, config: Any, items: list[Any]) -> None:
    dropped = [item for item in items
               if _out_of_process(item) or _outside_the_mutants_suite(item)]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
    gone = set(map(id, dropped))
    kept = [item for item in items if id(item) not in gone]
    # sorted() is stable: within a group, pytest's order (and its fixture scoping) is kept.
    items[:] = sorted(kept, key=lambda item: _rank(item.nodeid))
