"""Parameters, presets and resets of the live flight, applied at once; the replay of a recording.

asyncio runs one thing at a time and a step is synchronous, so a change made from any coroutine
lands between two steps: no command queue, no shadow config. Parameter values are validated once,
by :func:`sim_core.params.apply_changes` (inside :meth:`sim_core.Simulation.set_params`); the only
checks here are the live server's own rules (the twin stays on, the speed's range, the seed).

Every reset, preset, replay start or stop increments :attr:`Control.epoch`: the one place a
restart is known.

The lab steps :attr:`Control.source`: the live :class:`~sim_core.Simulation`, or a :class:`Replay`
of a recorded file's rows. Both give ``step_row()``, ``field_names``, ``schema()``, ``t_s`` and
``sample_time_s``. During a replay the parameters are the file's: every change but ``speed`` is
refused (:data:`REPLAY_REFUSED`), a reset goes back to the file's first row.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, get_args

import numpy as np

from sim_core import SimConfig, Simulation, scenarios
from sim_core.params import flat_params
from sim_core.recording import run_config

from .schemas import SEED_MAX, Action, check_speed, safe_text, without_echo

log = logging.getLogger(__name__)

ACTIONS: tuple[str, ...] = get_args(Action)
TWIN_REFUSED = "twin: the live server always flies the fixed-gain twin"
REPLAY_REFUSED = "replay: parameters are read from the file"
#: Sample time of a replayed file of one row (nothing to measure it from), s.
DEFAULT_SAMPLE_TIME_S: float = 0.02
#: Columns a replayed file may have (a tetherlab recording has 157), and the length of a name.
MAX_REPLAY_FIELDS: int = 1000
MAX_FIELD_NAME_CHARS: int = 100


class Source(Protocol):
    """What the lab steps: the live simulation or a replay."""

    @property
    def field_names(self) -> tuple[str, ...]:
        """Names of a row's values, in order."""

    @property
    def t_s(self) -> float:
        """Time of the next row, s."""

    def step_row(self) -> np.ndarray:
        """The next row, a new float64 array (and advance)."""

    def schema(self) -> list[dict[str, str]]:
        """The row's fields as ``{name, unit, meaning}``."""


class Replay:
    """A recorded flight, stepped one row at a time in place of the simulation.

    Parameters
    ----------
    names : sequence of str
        Column names (a ``t_s`` column is required).
    rows : array_like
        The rows, shape ``(n, len(names))``.
    fields : sequence of mapping
        Per column ``{name, unit, meaning}`` (missing entries read as empty).
    name : str
        What the file is called (shown in the state).
    run : mapping, optional
        The recorded run, ``{"scenario", "seed", "params"}``, already validated
        (:func:`sim_core.recording.read_run`); None when the file does not describe it.

    Raises
    ------
    ValueError
        ``"file: <reason>"`` for a file the lab cannot replay: no rows, no ``t_s``, a time that
        does not increase, duplicate or unusable names.
    """

    def __init__(self, names: Sequence[str], rows: Any, fields: Sequence[Mapping[str, Any]], *,
                 name: str, run: Mapping[str, Any] | None = None) -> None:
        names = tuple(str(n) for n in names)
        if not names or len(names) > MAX_REPLAY_FIELDS:
            raise ValueError(f"file: must have 1 to {MAX_REPLAY_FIELDS} columns")
        if any(not n or len(n) > MAX_FIELD_NAME_CHARS or safe_text(n) != n for n in names) \
                or len(set(names)) != len(names):
            raise ValueError("file: column names must be distinct, printable and at most "
                             f"{MAX_FIELD_NAME_CHARS} characters")
        if "t_s" not in names:
            raise ValueError("file: has no t_s column (not a tetherlab telemetry recording)")
        data = np.asarray(rows, dtype=np.float64)
        if data.ndim != 2 or data.shape[1] != len(names) or data.shape[0] == 0:
            raise ValueError("file: has no rows")
        t = data[:, names.index("t_s")]
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError("file: t_s must be finite and increase from row to row")
        meta = {str(f.get("name", "")): f for f in fields}
        self.name = safe_text(name)
        self.run = run
        #: The recorded flight's configuration (None when the file does not describe its run).
        self.config = run_config(run) if run is not None else None
        self.field_names = names
        self._schema = [{"name": n, "unit": safe_text(str(meta.get(n, {}).get("unit", ""))),
                         "meaning": safe_text(str(meta.get(n, {}).get("meaning", "")))}
                        for n in names]
        self._rows = data
        self._t = t
        self.sample_time_s = float(np.median(np.diff(t))) if t.size > 1 else DEFAULT_SAMPLE_TIME_S
        self.position = 0

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def done(self) -> bool:
        """Every row has been stepped."""
        return self.position >= len(self._rows)

    @property
    def t_s(self) -> float:
        """Time of the next row (one sample time past the last once done), s."""
        if self.done:
            return float(self._t[-1]) + self.sample_time_s
        return float(self._t[self.position])

    @property
    def t0_s(self) -> float:
        """Time of the first row, s."""
        return float(self._t[0])

    @property
    def t1_s(self) -> float:
        """Time of the last row, s."""
        return float(self._t[-1])

    def step_row(self) -> np.ndarray:
        """The next row, a new float64 array; ``IndexError`` once done."""
        if self.done:
            raise IndexError("replay: the file has no more rows")
        row = self._rows[self.position].copy()
        self.position += 1
        return row

    def rewind(self) -> None:
        """Back to the first row."""
        self.position = 0

    def schema(self) -> list[dict[str, str]]:
        """The file's fields as ``{name, unit, meaning}``."""
        return [dict(f) for f in self._schema]


def live_config(name: str) -> SimConfig:
    """The preset ``name`` as the live server flies it: with the fixed-gain twin."""
    return dataclasses.replace(scenarios.get(name), twin=True)


def check_seed(seed: Any) -> int | None:
    """``seed`` if it is None or an integer in [0, SEED_MAX], else ``ValueError("seed: ...")``."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError("seed: must be an integer")
    if not 0 <= seed <= SEED_MAX:
        raise ValueError(f"seed: must be between 0 and {SEED_MAX}")
    return seed


def check_action(action: Any) -> str:
    """``action`` if it is one of :data:`ACTIONS`, else ``ValueError("action: ...")``."""
    if not isinstance(action, str) or action not in ACTIONS:
        raise ValueError(f"action: must be one of {', '.join(ACTIONS)}")
    return action


class Control:
    """The live flight and every change to it.

    Parameters
    ----------
    preset : str
        Scenario to start from (always flown with the fixed-gain twin).
    seed : int
        Initial random seed.
    """

    def __init__(self, preset: str = "paper", seed: int = 0) -> None:
        self.sim = Simulation(live_config(preset), seed=seed)
        self.preset_name = preset
        self.epoch = 0
        #: The recording being replayed (None: the live flight).
        self.replay: Replay | None = None

    @property
    def source(self) -> Simulation | Replay:
        """What the lab steps: the replay if there is one, else the live simulation."""
        return self.replay if self.replay is not None else self.sim

    @property
    def mode(self) -> str:
        """``"replay"`` or ``"live"``."""
        return "live" if self.replay is None else "replay"

    @property
    def sample_time_s(self) -> float:
        """Time between two rows of the source, s."""
        if self.replay is not None:
            return self.replay.sample_time_s
        return self.sim.config.sample_time_s

    def params(self) -> dict[str, Any]:
        """Every flat parameter of the flight (``speed`` belongs to the pacer): during a replay,
        the recorded flight's when the file describes them."""
        if self.replay is not None and self.replay.run is not None:
            return dict(self.replay.run["params"])
        return flat_params(self.sim.config)

    def apply(self, changes: Mapping[str, Any]) -> float | None:
        """Apply flat parameter changes (and return a valid ``speed`` if one was given).

        All or nothing: nothing changes unless every value is valid.

        Raises
        ------
        ValueError
            ``"<field>: <reason>"``, never echoing the value.
        """
        if not isinstance(changes, Mapping):
            raise ValueError("params: must be a JSON object mapping parameter names to values")
        sim_changes = dict(changes)
        if sim_changes.get("twin", True) is False:
            raise ValueError(TWIN_REFUSED)
        speed = check_speed(sim_changes.pop("speed")) if "speed" in sim_changes else None
        if not sim_changes:
            return speed
        if self.replay is not None:
            raise ValueError(REPLAY_REFUSED)
        try:
            self.sim.set_params(**sim_changes)  # the one validation: apply_changes
        except ValueError as exc:
            raise ValueError(without_echo(str(exc))) from None
        except TypeError:  # a name that is not a valid keyword (e.g. a lone surrogate)
            raise ValueError("params: unknown parameter name") from None
        except Exception as exc:  # a defect in a check must not become a 500 or stop the loop
            log.exception("unexpected error applying %s", sorted(map(repr, sim_changes)))
            field = next(iter(sim_changes)) if len(sim_changes) == 1 else "params"
            raise ValueError(without_echo(f"{field}: cannot be applied "
                                          f"({type(exc).__name__})")) from None
        return speed

    def reset(self, seed: int | None = None) -> None:
        """Back to t = 0 with the current parameters (``seed`` replaces the seed if given).

        During a replay: back to the file's first row (a recording has no seed to replace).
        """
        seed = check_seed(seed)
        if self.replay is not None:
            self.replay.rewind()
        else:
            self.sim.reset(seed)
        self.epoch += 1

    def start_replay(self, replay: Replay) -> None:
        """Step ``replay`` from its first row instead of the live flight."""
        replay.rewind()
        self.replay = replay
        self.epoch += 1

    def preset(self, name: str, seed: int | None = None) -> None:
        """Restart the live flight from the scenario ``name`` (ending a replay), keeping the seed
        unless ``seed`` is given."""
        if not isinstance(name, str) or name not in scenarios.NAMES:
            raise ValueError(f"name: must be one of {', '.join(scenarios.NAMES)}")
        seed = check_seed(seed)
        self.sim = Simulation(live_config(name), seed=self.sim.seed if seed is None else seed)
        self.preset_name = name
        self.replay = None
        self.epoch += 1
