"""The takeover queue (its durable store and zenoh service) and its workers (oracle, human)."""
