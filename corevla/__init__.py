"""corevla: shared contracts of every role (config, wire schemas, scenarios, policy, replay, transport)."""
