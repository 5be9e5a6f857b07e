import numpy as np
import pytest

from rehab_ilc.models.arm import TwoLinkArm

PAPER_ARM = TwoLinkArm()
# a deliberately asymmetric arm so that swapped indices cannot hide
ODD_ARM = TwoLinkArm(masses=(1.6, 1.2), lengths=(0.33, 0.41), com=(0.14, 0.19), inertias=(0.021, 0.013), gravity=9.81)


@pytest.fixture(params=["paper", "odd"])
def arm(request):
    return PAPER_ARM if request.param == "paper" else ODD_ARM


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
