"""Dataset validation: checks over raw streams and aligned episodes -> report.json/html.

`validate(target, profile, horizon)` runs every registered check (see `findings.CHECKS`)
over a LeRobot dataset folder or raw recordings and returns the report and plot data.
"""
from wp_data.validate.findings import CHECKS, Config, Finding  # noqa: F401  (registry first)
from wp_data.validate import camera_sync, chunks, episodes, gripper, images  # noqa: F401,E402
from wp_data.validate.run import Validation, check_episode, validate  # noqa: F401,E402
