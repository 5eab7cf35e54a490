"""pandas is the ``notebook`` extra, not a dependency of the lab: without it,
:func:`sim_core.recording.to_dataframe` says which extra to install (the image, which goes
without pandas, is checked by ``scripts/container_check.sh``)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from sim_core import recording


def test_to_dataframe_without_pandas_names_the_notebook_extra(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pandas", None)  # "import pandas" raises ImportError
    columns = {"t_s": np.array([0.0, 0.02]), "mass_kg": np.array([1.5, 1.5])}
    with pytest.raises(ImportError, match=r"^to_dataframe needs pandas: .*tetherlab\[notebook\]"):
        recording.to_dataframe(columns)
