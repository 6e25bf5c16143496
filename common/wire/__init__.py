"""The wire contract and its transport: msgpack codec, message schemas, zenoh sessions, TLS/ACL."""
