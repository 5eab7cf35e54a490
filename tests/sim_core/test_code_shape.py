"""The engine's shape: small functions, one module per concern, the layouts declared once.

A function of sim_core longer than a screen hides its concerns; the compiled loop must read one
line per concern; and the compiled code must read its rows by the layouts' names, never by
numbers written by hand.
"""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import sim_core
from sim_core import engine

SIM_CORE = Path(sim_core.__file__).parent
MAX_LINES = 120


def _functions() -> list[tuple[str, ast.FunctionDef]]:
    out = []
    for path in sorted(SIM_CORE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                out.append((f"{path.name}:{node.name}", node))
    return out


def test_no_function_in_sim_core_is_longer_than_a_screen() -> None:
    long = [(name, node.end_lineno - node.lineno + 1) for name, node in _functions()
            if node.end_lineno - node.lineno + 1 > MAX_LINES]
    assert not long, long


def test_the_engines_loop_reads_one_line_per_concern() -> None:
    body = inspect.getsource(engine._fly.py_func).split("for j in range(n_steps):", 1)[1]
    calls = re.findall(r"\b(_\w+)\(", body)
    assert calls[:9] == ["_sense", "_identify", "_adapt", "_control", "_mix", "_advance",
                         "_faults", "_carry", "_count"]
    assert len(body.strip().splitlines()) <= 16


def test_the_compiled_code_reads_rows_by_name() -> None:
    """No row offset is a bare number: ``fp[3]``-style indexing of the flight's rows is refused
    (small per-channel offsets added to a named field, ``fp[FP.b0 + c]``, are the layout's)."""
    rows = r"\b(fp|ip|sf|si|mp|me|ac|cf|p|q)\[\s*\d+\s*[\],]"
    for name in ("engine.py", "quadrotor.py", "controller.py", "estimator_rows.py", "wind.py",
                 "references.py", "linear_plant.py", "tether.py", "integrators.py"):
        text = (SIM_CORE / name).read_text()
        assert not re.findall(rows, text), name
