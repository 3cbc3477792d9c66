"""Inverse RL: tabular MDPs, soft value iteration, MaxEnt IRL, GPIRL and continuous IOC.

Import from the modules (``rewardgp.irl.mdp``, ``rewardgp.irl.maxent``, ``rewardgp.irl.gpirl``,
``rewardgp.irl.ioc``, ...); each reads top to bottom as its paper does.
"""
