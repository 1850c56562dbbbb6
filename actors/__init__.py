"""The actor role: closed-loop rollouts, failure detectors, episode recording."""
