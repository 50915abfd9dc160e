"""The fast batched simulator: the DQCT step (torch and compiled kernels).
"""
