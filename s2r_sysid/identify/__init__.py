"""Identification: windows from logs, CasADi (IPOPT) and scipy fitters, identifiability.

``FitOptions`` (``identify.options``) holds every option of ``identify.fit.fit_episodes``.
"""

from s2r_sysid.identify.options import FitOptions

__all__ = ["FitOptions"]
