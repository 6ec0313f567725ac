"""Dexterous robot grasping in MuJoCo (GRAFF): the Adroit env, B.3 noise, policies, rollouts.

    >>> from grabdata.sim.env import GraspEnv
    >>> env = GraspEnv("mug", render=False)
    >>> obs, info = env.reset(seed=0)
    >>> obs["proprio"].shape, obs["distances"].shape
    ((60,), (6,))

Rendering is off-screen: importing this package sets ``MUJOCO_GL=egl``
when the variable is unset (set it yourself, e.g. to ``osmesa``, before
importing grabdata.sim or mujoco to choose another backend; it has no effect
once mujoco has been imported).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
