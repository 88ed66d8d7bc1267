"""The robot runtime: a policy server speaking the openpi websocket protocol."""
