"""Trainers: robot grasp policies (PPO, behaviour cloning), the affordance segmentation model, and GrabNet.

Submodules are imported on demand (torch-heavy): :mod:`grabdata.train.networks`
(GRAFF A.2 actor-critic, affordance U-Net), :mod:`grabdata.train.policy` (PPO +
GAE, behaviour cloning, checkpoints), :mod:`grabdata.train.affordance` (Dice-loss
segmentation on rendered object images), :mod:`grabdata.train.grabnet` (GrabNet).
"""
