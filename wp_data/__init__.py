"""wp_data: the data pipeline for World Pilot style robot learning."""
import logging as _logging
import os as _os

__version__ = "0.1.0"

# lerobot warns with a full traceback whenever torchcodec cannot find system FFmpeg
# libraries and then uses PyAV, which is what we decode with anyway.
_logging.getLogger("lerobot.utils.import_utils").setLevel(_logging.ERROR)

# SVT-AV1 (lerobot's default video codec) prints its whole configuration per video at
# the default log level and warns about tiny test images; keep its errors only.
_os.environ.setdefault("SVT_LOG", "1")
