"""Every preset's per-trial numbers, pinned (see tests/make_golden.py)."""

import json
from pathlib import Path

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate

DATA = Path(__file__).parent.parent / "data"
PRESETS = sorted(p.stem.removeprefix("golden_") for p in DATA.glob("golden_*.json"))


@pytest.mark.parametrize("preset", PRESETS)
def test_preset_numbers_are_unchanged(preset):
    golden = json.loads((DATA / f"golden_{preset}.json").read_text())
    r = simulate(load_config(preset=preset, overrides=[f"simulation.iterations={len(golden)}"]))
    assert len(r.iterations) == len(golden)
    for got, want in zip(r.iterations, golden, strict=False):
        assert set(got) == set(want)
        for key, value in want.items():
            if isinstance(value, (bool, str)) or value is None:
                assert got[key] == value, (preset, got["k"], key)
            else:
                np.testing.assert_allclose(
                    got[key], value, rtol=1e-12, atol=0, err_msg=f"{preset} trial {got['k']} {key}"
                )


def test_all_presets_are_pinned():
    from rehab_ilc.io.config import available_presets

    assert sorted(available_presets()) == PRESETS
