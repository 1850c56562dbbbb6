"""The registry role: versioned, content-addressed checkpoints with aliases (next issue)."""
