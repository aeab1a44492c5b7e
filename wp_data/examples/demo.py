"""The demo's closed loop: `demo` runs it, `truncate` injects its corrupt recording (the
report is `wp_data.examples.demo_report`, the serving checks `wp_data.serving.probe`).

The demo is the shipped `pipelines/demo.yaml` run by the pipeline runner (`quick` picks its
`quick` preset): record scripted MuJoCo demos as MCAP with known defects -> validate the
raw recordings -> ingest (a truncated recording is quarantined) -> validate the dataset ->
train the tiny WAM on a broader, randomised corpus -> precompute the prior cache -> build
shards -> train the policy with and without priors -> evaluate both online in MuJoCo on
every perturbation axis -> `summary.md` / `summary.html`. Which file is where is the
pipeline file's business: its stages pass every path.
"""
from __future__ import annotations

from pathlib import Path

from wp_data.core.errors import UserError

DEMO_PIPELINE = "demo"   # the shipped pipelines/demo.yaml


def truncate(file: str | Path, keep_fraction: float = 0.6) -> Path:
    """Cut `file` to a fraction of its bytes: the demo's injected corrupt recording."""
    file = Path(file)
    if not 0 < keep_fraction < 1:
        raise UserError(f"truncate: keep_fraction must be in (0, 1), got {keep_fraction}")
    if not file.is_file():
        raise UserError(f"truncate: no file {file}")
    data = file.read_bytes()
    file.write_bytes(data[:int(len(data) * keep_fraction)])
    return file


def demo(out: str | Path = "demo_out", quick: bool = False, force: bool = False) -> list[dict]:
    """Run the shipped demo pipeline into `out` (`quick`: its CI-sized preset); returns the
    stage records. Its last stage writes `out/summary.md`."""
    from wp_data.pipeline.run import run_pipeline
    return run_pipeline(DEMO_PIPELINE, out=str(out), preset="quick" if quick else None, force=force)
