"""The policy: built-in policies, the ego-attention network and its checkpoints."""
