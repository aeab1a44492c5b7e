"""Local data never touches the network, whatever the environment says.

lerobot looks a dataset up on the Hub (`get_safe_version` -> `list_repo_refs`) whenever
its metadata fails to load from the local root, unless HF_HUB_OFFLINE is set. Every call
into lerobot on a local folder runs inside `local_only()`, which switches huggingface_hub
to offline mode for its duration, so such a lookup fails at once, without a request, and
becomes one clear error. `wp-data hub` commands, which need the network, do not use it.
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from wp_data.core.errors import UserError


@contextmanager
def local_only(what: str = "a local dataset") -> Iterator[None]:
    from huggingface_hub import constants
    from huggingface_hub.errors import OfflineModeIsEnabled
    before = constants.HF_HUB_OFFLINE
    constants.HF_HUB_OFFLINE = True    # read at each request (huggingface_hub's request hook)
    try:
        yield
    except OfflineModeIsEnabled:
        raise UserError(f"{what}: lerobot tried to reach the Hugging Face Hub for a local folder (its metadata "
                        f"did not load: incomplete or missing meta/ files); nothing was sent") from None
    finally:
        constants.HF_HUB_OFFLINE = before
