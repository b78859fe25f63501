"""Run folders written before the engine became a package (tests/golden/run-*, by tether 0.1.0 at
commit 4196c25) still load: the same parameters, the same actions, the same record."""

import json
from pathlib import Path

import numpy as np
import pytest

import tether
from helpers import load_script

GOLDEN = Path(__file__).resolve().parent / "golden"
EXPECTED = json.loads((GOLDEN / "run-folders.json").read_text())


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_an_old_run_folder_loads_and_acts_as_it_did(name):
    run = tether.load_run(GOLDEN / name)
    _, probe = load_script(GOLDEN.parents[1] / "tools" / "record_golden.py").datasets()
    assert run.step == EXPECTED[name]["step"]
    assert np.allclose(run.act(probe), EXPECTED[name]["act"], atol=1e-5)
    assert run.seeds == [1, 2]
