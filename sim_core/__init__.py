"""tetherlab's engine: the tethered, mass-varying quad-rotor of the paper (numpy; the estimator
rows and the batch kernel compiled with numba on first use).

Import this package for the simulation; it never imports a web framework.
"""

from . import lessons, recording, scenarios
from .batch import fly_metrics
from .controller import closed_loop_polynomial, pid_coefficients
from .estimator import PlackettRLS, rls_update
from .linear_plant import double_integrator_zoh
from .params import (
    CHANNELS,
    EstimatorParams,
    PIDAGains,
    QuadParams,
    References,
    SimConfig,
    TetherParams,
    WindParams,
    apply_changes,
    flat_params,
)
from .quadrotor import MIX, derivative, hover_speed_radps, linear_gains, mix
from .recording import to_dataframe
from .simulation import FlightView, Simulation
from .telemetry import field_names, schema, schema_dicts

__all__ = [
    "CHANNELS",
    "MIX",
    "EstimatorParams",
    "FlightView",
    "PIDAGains",
    "PlackettRLS",
    "QuadParams",
    "References",
    "SimConfig",
    "Simulation",
    "TetherParams",
    "WindParams",
    "apply_changes",
    "closed_loop_polynomial",
    "derivative",
    "double_integrator_zoh",
    "field_names",
    "flat_params",
    "fly_metrics",
    "hover_speed_radps",
    "lessons",
    "linear_gains",
    "mix",
    "pid_coefficients",
    "recording",
    "rls_update",
    "scenarios",
    "schema",
    "schema_dicts",
    "to_dataframe",
]
