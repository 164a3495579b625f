"""The simulated rig: the nonlinear two-cart plant (:mod:`rig.sim.plant`), its batch form
(:mod:`rig.sim.batch`) and the fast closed-loop runner (:mod:`rig.sim.runner`); the physics
itself is in :mod:`rig.sim.kernels`. See ``docs/simulator.md``.
"""
