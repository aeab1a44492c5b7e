"""Serving: the Cosmos / World Pilot websocket protocol, the WAM and policy servers, probe."""
