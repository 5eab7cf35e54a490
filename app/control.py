"""Parameters, presets and resets of the live flight, applied at once.

asyncio runs one thing at a time and a step is synchronous, so a change made from any coroutine
lands between two steps: no command queue, no shadow config. Parameter values are validated once,
by :func:`sim_core.params.apply_changes` (inside :meth:`sim_core.Simulation.set_params`); the only
checks here are the live server's own rules (the twin stays on, the speed's range, the seed).

Every reset or preset increments :attr:`Control.epoch`: the one place a restart is known.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any, get_args

from sim_core import SimConfig, Simulation, scenarios
from sim_core.params import flat_params

from .schemas import SEED_MAX, Action, check_speed, without_echo

log = logging.getLogger(__name__)

ACTIONS: tuple[str, ...] = get_args(Action)
TWIN_REFUSED = "twin: the live server always flies the fixed-gain twin"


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

    def params(self) -> dict[str, Any]:
        """Every flat parameter of the flight (``speed`` belongs to the pacer)."""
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
        """Back to t = 0 with the current parameters (``seed`` replaces the seed if given)."""
        self.sim.reset(check_seed(seed))
        self.epoch += 1

    def preset(self, name: str, seed: int | None = None) -> None:
        """Restart from the scenario ``name``, keeping the seed unless ``seed`` is given."""
        if not isinstance(name, str) or name not in scenarios.NAMES:
            raise ValueError(f"name: must be one of {', '.join(scenarios.NAMES)}")
        seed = check_seed(seed)
        self.sim = Simulation(live_config(name), seed=self.sim.seed if seed is None else seed)
        self.preset_name = name
        self.epoch += 1
