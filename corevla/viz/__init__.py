"""Seeing the loop: Rerun recordings of episodes, takeovers and rounds, and the reports' plots.

=====================================  ======================================================
module                                 what it draws
=====================================  ======================================================
:mod:`corevla.viz.episode`             one recorded episode (MCAP) as a Rerun recording
:mod:`corevla.viz.takeover`            a takeover: the shared prefix, then both futures
:mod:`corevla.viz.rounds`              a round's report: per-family results, takeovers used
:mod:`corevla.viz.plots`               matplotlib PNGs for the round and gate reports
=====================================  ======================================================

Everything is drawn with Rerun's own archetypes (boxes, line strips, scalars, bar charts, a
text log) on the ``sim_time`` timeline (seconds since the episode's start), with a blueprint
that lays out the views; :func:`corevla.viz.episode.deliver` saves, spawns or serves it.
"""
