import dataclasses
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from uavfusion.pipeline.truth.flight import simulate
from uavfusion.pipeline.truth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
REALDATA = ROOT.parent / "shared" / "realdata"


@cache
def simulated(name, **changes):
    """(spec, truth, forces, profile) of an example, cached for the session."""
    spec = load_spec(EXAMPLES / f"{name}.toml")
    if changes:
        spec = dataclasses.replace(spec, **changes)
    return (spec, *simulate(spec))


def stack(d, *names):
    return np.stack([d[n] for n in names], axis=1)


@pytest.fixture
def store(tmp_path):
    from uavfusion.datasets.store import Store

    return Store(tmp_path / "store")
