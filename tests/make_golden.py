"""Write the per-trial numbers of every preset to tests/data/golden_<preset>.json.

Run once from a state whose numbers are trusted (``python tests/make_golden.py``); the test
``tests/simulation/test_golden.py`` then pins every later change of the compiled path to them
(1e-12 relative), so an optimisation that changes a result cannot pass unnoticed.
"""

import json
from pathlib import Path

from rehab_ilc.io.config import available_presets, load_config
from rehab_ilc.simulation.session import simulate

OUT = Path(__file__).parent / "data"
# enough trials to exercise learning, few enough to keep the test fast
TRIALS = {"paper": 5, "robust": 40, "impedance": 15, "impedance-pam": 10}

if __name__ == "__main__":
    for preset in available_presets():
        r = simulate(load_config(preset=preset, overrides=[f"simulation.iterations={TRIALS[preset]}"]))
        (OUT / f"golden_{preset}.json").write_text(json.dumps(r.iterations, indent=1))
        print(preset, len(r.iterations))
