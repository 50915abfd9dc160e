"""The upper level: the bilevel policy, PPO, SAC (the off-policy upper level) and the
vectorised environment adapters.
"""
