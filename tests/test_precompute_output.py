"""Precompute's output: one writer at a time, never over what it did not write, no NaN priors."""
from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from support.blob_episodes import shared_blob_dataset, untrained_wam_dir  # noqa: E402

from wp_data.cache.precompute import PrecomputeOptions, precompute  # noqa: E402
from wp_data.cache.prior_cache import PriorCache, dataset_fingerprint  # noqa: E402
from wp_data.cli import main  # noqa: E402
from wp_data.core.errors import UserError  # noqa: E402
from wp_data.wam.interface import WamBackend, WamBatch, WamOutput  # noqa: E402
from wp_data.wam.open import open_wam  # noqa: E402

ONE = ["--episodes", "0", "--batch-size", "8"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    dataset = shared_blob_dataset(tmp_path_factory)
    return dataset, untrained_wam_dir(tmp_path_factory.mktemp("wam") / "wam")


class WrappedWam(WamBackend):
    """A tiny WAM with a hook on each answer (one call per episode)."""

    def __init__(self, inner, hook):
        self.inner, self.hook, self.calls = inner, hook, 0
        self.spec, self.batch_size = inner.spec, inner.batch_size

    def predict(self, batch: WamBatch) -> WamOutput:
        self.calls += 1
        return self.hook(self.calls, self.inner.predict(batch))


def test_a_second_run_into_the_same_out_refuses_at_once_naming_the_holder(setup, tmp_path, capsys):
    dataset, wam_dir = setup
    out = tmp_path / "cache"
    entered, gate = threading.Event(), threading.Event()

    def hold(calls, answer):
        entered.set()
        assert gate.wait(60)
        return answer

    results = {}
    with open_wam(str(wam_dir), batch_size=8) as inner:
        first = threading.Thread(target=lambda: results.setdefault("m", precompute(
            dataset, str(wam_dir), out, PrecomputeOptions(batch_size=8, episodes=[0, 1]), wam=WrappedWam(inner, hold))))
        first.start()
        try:
            assert entered.wait(60)
            assert main(["precompute", str(dataset), "--wam", str(wam_dir), "--out", str(out), *ONE]) == 2
            err = capsys.readouterr().err
            assert f"{out}: in use by `wp-data precompute` (pid {os.getpid()} on" in err
        finally:
            gate.set()
            first.join(60)
    assert results["m"]["rows"] == 80 and PriorCache.open(out).manifest["rows"] == 80   # the first run finished


def test_other_outputs_are_refused_unless_overwrite_and_inputs_always(setup, tmp_path, tmp_path_factory, capsys):
    dataset, wam_dir = setup
    out = tmp_path / "cache"
    assert main(["precompute", str(dataset), "--wam", str(wam_dir), "--out", str(out), *ONE]) == 0
    assert main(["precompute", str(dataset), "--wam", str(wam_dir), "--out", str(out), *ONE]) == 0   # done: kept

    other = shared_blob_dataset(tmp_path_factory, episodes=2, length=30)
    assert main(["precompute", str(other), "--wam", str(wam_dir), "--out", str(out), *ONE]) == 2
    assert "holds a finished cache of another dataset/WAM/episode set" in capsys.readouterr().err
    assert PriorCache.open(out).manifest["dataset"]["fingerprint"] == dataset_fingerprint(dataset)
    assert main(["precompute", str(other), "--wam", str(wam_dir), "--out", str(out), *ONE, "--overwrite"]) == 0
    assert PriorCache.open(out).manifest["dataset"]["fingerprint"] == dataset_fingerprint(other)

    user = tmp_path / "thesis"
    user.mkdir()
    (user / "thesis.tex").write_text("years of work")
    assert main(["precompute", str(dataset), "--wam", str(wam_dir), "--out", str(user), *ONE]) == 2
    assert "is not an output of `wp-data precompute`" in capsys.readouterr().err
    assert (user / "thesis.tex").read_text() == "years of work"

    for victim in (dataset, wam_dir, Path(dataset).parent):
        assert main(["precompute", str(dataset), "--wam", str(wam_dir), "--out", str(victim), *ONE,
                     "--overwrite"]) == 2
        assert "is, contains or lies inside the input" in capsys.readouterr().err
    assert PriorCache.open(out).manifest["rows"] == 30 and (Path(dataset) / "meta" / "info.json").exists()


def test_non_finite_priors_stop_precompute_naming_episode_and_frame(setup, tmp_path, capsys):
    dataset, wam_dir = setup

    def poison(calls, answer):
        if calls == 2:   # the second episode, frame 17
            answer.latents[17, 1, 0, 0, 0] = np.nan
        return answer

    out = tmp_path / "nan"
    with open_wam(str(wam_dir), batch_size=8) as inner, pytest.raises(
            UserError, match=r"episode 3 frame 17: WAM latents \(as stored, float16\): 1 non-finite values"):
        precompute(dataset, str(wam_dir), out, PrecomputeOptions(batch_size=8, episodes=[2, 3]),
                   wam=WrappedWam(inner, poison))
    assert not (out / "manifest.json").exists()

    # a WAM whose weights hold NaN, from the command line: exit 2, one line, no cache
    import torch
    from wp_data.wam.tiny import TinyWam
    broken = TinyWam.load(wam_dir)
    with torch.no_grad():
        broken.net.action.bias[3] = float("nan")
    broken.save(tmp_path / "nan_wam")
    assert main(["precompute", str(dataset), "--wam", str(tmp_path / "nan_wam"), "--out", str(out), *ONE]) == 2
    assert "episode 0 frame 0: WAM trajectory (as stored, float16): 1 non-finite values (first at index (0, 3)" \
        in capsys.readouterr().err
    assert not (out / "manifest.json").exists()

    # float16 overflow is caught too: the cache stores what a WAM says in float16
    overflow = r"episode 0 frame \d+: WAM latents \(as stored, float16\)"
    with open_wam(str(wam_dir), batch_size=8) as inner, pytest.raises(UserError, match=overflow):
        precompute(dataset, str(wam_dir), tmp_path / "huge", PrecomputeOptions(batch_size=8, episodes=[0]),
                   wam=WrappedWam(inner, lambda c, a: WamOutput(a.latents * 1e6, a.trajectory, a.value)))
