"""The learner role: the pre-stage (behaviour cloning with DAgger), preference pairs from takeovers,
and refinement rounds (DPO with anchor and KL; the bc and dpo-no-anchor baselines)."""
