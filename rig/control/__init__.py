"""Control from encoder counts: estimators (:mod:`rig.control.estimator`), state feedback
(:mod:`rig.control.feedback`), SMC via ALQR (:mod:`rig.control.smc`), the Xi rule
(:mod:`rig.control.xi`) and the per-tick stack (:mod:`rig.control.stack`); the arithmetic
itself is in :mod:`rig.control.kernels`. The contract is :mod:`rig.control.base`.
"""
