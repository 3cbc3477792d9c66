"""Tasks: they turn parameters into rollouts and outcome features, or build an MDP and its features.

Tasks know nothing of learners (DESIGN.md). Import from the modules, e.g.
``from rewardgp.tasks.via_point import ViaPointTask``; this package re-exports nothing, so that
each task module can grow on its own.
"""
