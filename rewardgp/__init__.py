"""rewardgp: learning reward functions from people, in PyTorch.

Active reward learning from ratings (Daniel et al. 2014, 2015) and inverse reinforcement
learning from demonstrations (Ziebart et al. 2008; Levine et al. 2011; Levine and Koltun
2012), on one set of parts: GPyTorch reward models, BoTorch acquisition functions and one
autograd optimiser.
"""

__version__ = "0.1.0"
