"""The learner role: pre-stage behaviour cloning, preference pairs and DPO rounds (next issues)."""
