"""The QP lower level: the problem type, the differentiable layer, the native solvers
(batched interior point, dual active set, their compiled kernels) and the cvxpy reference.
"""
