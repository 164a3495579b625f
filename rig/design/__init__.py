"""Controller design: the robust ALQR gain by LMI (eq. 13), Riccati baselines, analysis.

Public names (docs/decisions/0001-module-contracts.md): :func:`design_lmi`,
:class:`DesignResult`, :func:`lqr_gain`, :func:`amplified_lqr_gain`,
:func:`resolve_gain`, :class:`GainChoice`; :mod:`rig.design.analysis` has
``analyze_gain``. cvxpy is imported only when a problem is solved.
"""

from rig.design.gains import GAIN_NAMES, GainChoice, cached_lmi_design, parse_gain, resolve_gain
from rig.design.lmi import DEFAULT_EPS, DEFAULT_SCALING, DesignResult, design_lmi
from rig.design.riccati import amplified_lqr_gain, lqr_gain, prakash_margins

__all__ = [
    "DEFAULT_EPS",
    "DEFAULT_SCALING",
    "GAIN_NAMES",
    "DesignResult",
    "GainChoice",
    "amplified_lqr_gain",
    "cached_lmi_design",
    "design_lmi",
    "lqr_gain",
    "parse_gain",
    "prakash_margins",
    "resolve_gain",
]
