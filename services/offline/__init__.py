"""Offline applications: closed-loop runs of the simulated bench and the paper's reproduction.

They sit above both :mod:`bench_sim` (the plant) and :mod:`pfc_core` (the
controllers) and build both from one configuration through
:mod:`services.assembly`, the same way the fast-loop service does.
"""
