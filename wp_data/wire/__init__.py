"""What travels between processes: the msgpack-over-websocket protocol both servers speak, and
the openpi codec."""
