"""Nonlinear least-squares lower levels: the problem type (core) and the theseus-ai layer
(optional extra, imported lazily).
"""
