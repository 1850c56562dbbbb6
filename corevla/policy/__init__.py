"""The policy: built-in policies, the ego-attention network and its checkpoints."""

#: the built-in policies (:mod:`corevla.policy.builtin`); named here, where checking a config
#: finds them without importing the simulator
BUILTIN_POLICIES = ("idm", "constant", "random")
#: ``actor.policy`` of a registry reference: ``registry:@champion``
REGISTRY_PREFIX = "registry:"
