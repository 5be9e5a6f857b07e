"""Run the whole benchmark suite (the same as ``rehab-ilc bench``) and the per-piece profile.

    python benchmarks/run.py            # table, then the cost of each piece of a control period
    python benchmarks/run.py --json     # the figures as JSON (as ``rehab-ilc bench --json``)

Needs ``pip install ".[bench]"``. Timings are of this machine; compare ratios.
"""

import sys

from rehab_ilc.bench import main

if __name__ == "__main__":
    main(as_json="--json" in sys.argv, quick="--quick" in sys.argv)
    if "--json" not in sys.argv:
        from pieces import report

        report()
