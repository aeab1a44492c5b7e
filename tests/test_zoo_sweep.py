"""The second half of the rig zoo's sweep (tests/test_zoo.py has the first and the judges), in a
file of its own so the suite's two pytest-xdist workers, a file each, share the 200 draws."""
from __future__ import annotations

import pytest

from test_zoo import SWEEP_THERE, assert_right_or_said


@pytest.mark.slow
@pytest.mark.parametrize("seed", SWEEP_THERE)
def test_the_sweep_is_never_silently_wrong(seed, tmp_path):
    assert_right_or_said(seed, tmp_path)
