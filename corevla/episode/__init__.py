"""Closed-loop episodes, shared by every role that drives or judges one: the rollout
(:func:`~corevla.episode.rollout.run_episode`), the failure detectors, the episode metrics
and MCAP recording. Actors drive with it, takeover workers and the queue re-simulate with
it, the gate evaluates with it."""
