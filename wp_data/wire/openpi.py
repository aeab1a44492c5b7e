"""openpi's policy protocol, answered by `wp-data serve policy` beside World Pilot's.

openpi's `WebsocketClientPolicy(host, port)` reads the metadata map sent on connect, then
`infer(obs)` sends the bare observation map (msgpack with the same numpy convention as
wp_data.wire.protocol) and returns the bare reply map; a text frame is raised on the client as a
server error. Its LIBERO example sends

    {"observation/image": HxWx3 uint8, "observation/wrist_image": HxWx3 uint8,
     "observation/state": (8,) eef xyz + axis-angle + finger qpos 2, "prompt": str}

with both images upright (the raw render rotated 180 degrees: our LIBERO convention, see
libero_env) and reads `reply["actions"]`, a (K, 7) chunk of OSC deltas + gripper. So
openpi's LIBERO client runs against our policies unchanged.

Which request key feeds which camera is data (`OPENPI_KEYS`: LIBERO's two keys for the
Panda's camera names, `observation/images/<camera>` for any other); the state and action
dims are the policy's (`PolicyIO`), so a Panda/LIBERO run answers (K, 7) to an (8,) state. The server's side (a request to a
policy observation, the reply) is wp_data.serving.policy_server's; the client's is
wp_data.policies.adapters.OpenPIPolicy.
"""
from __future__ import annotations


from wp_data.embodiments import openpi_keys

IMAGE, WRIST, STATE, PROMPT = "observation/image", "observation/wrist_image", "observation/state", "prompt"
# camera name -> openpi request key: LIBERO's keys under the simulated robots' camera names and
# the LeRobot LIBERO names (wp_data/embodiments/)
OPENPI_KEYS = openpi_keys()


def image_key(camera: str) -> str:
    """The openpi request key that carries `camera`."""
    return OPENPI_KEYS.get(camera, f"observation/images/{camera}")


def is_openpi_request(request: dict) -> bool:
    """An openpi observation map (it has no "type" and carries openpi's `observation/...` keys)."""
    return "type" not in request and any(isinstance(k, str) and k.startswith("observation/") for k in request)
