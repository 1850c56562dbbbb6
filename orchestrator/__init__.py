"""The orchestrator: the corevla CLI, the embedded launcher, and (later) the loop and the gate."""
