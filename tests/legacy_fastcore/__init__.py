"""The tracker's cores as they were before the fast-core work (commit 4b8bfb0), for equality tests.

Verbatim copies of runtime/estimator/{imm,kalman,motion,observation}.py and
runtime/predictor/{atp,common}.py, their imports pointed at each other; do not edit.
"""
