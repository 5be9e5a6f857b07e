"""``rehab-ilc bench``'s batch figures time the kernel the batch really calls."""

import pytest

from rehab_ilc import bench
from rehab_ilc.simulation import batch

pytestmark = pytest.mark.slow


def test_the_batch_kernel_is_timed_and_its_share_is_a_fraction_of_the_whole():
    before = batch.run_sessions
    res = bench.bench_batch(members=8, trials=2)
    assert batch.run_sessions is before  # the timing wrapper is taken off again
    assert res["batch_members"] == 8 and res["batch_trials"] == 2
    assert 0.0 < res["batch_end_to_end_share"] <= 1.0
    assert res["batch_kernel_steps_per_s"] >= res["batch_steps_per_s"] > 0
    assert res["batch_configs_kernel_steps_per_s"] >= res["batch_configs_steps_per_s"] > 0
    assert res["batch_python_us_per_member"] >= 0 and res["batch_thread_scaling"] > 0
