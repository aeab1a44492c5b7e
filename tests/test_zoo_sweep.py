"""The second half of the rig zoo's sweep (tests/test_zoo.py has the first and the judges), in a
file of its own so the suite's two pytest-xdist workers, a file each, share the 200 draws."""
from __future__ import annotations

import pytest

from support import zoo
from test_zoo import SWEEP_THERE, judged


@pytest.mark.slow
@pytest.mark.parametrize("seed", SWEEP_THERE)
def test_the_sweep_is_never_silently_wrong(seed, tmp_path):
    d = zoo.draw(seed)
    wrong = judged(d, tmp_path)
    assert not wrong, f"{d}:\n" + "\n".join(wrong)
