"""``FitOptions``: every option of ``identify.fit.fit_episodes``, in one frozen record that
``diagnose``, ``select`` and ``validate`` pass on (light: no solver is imported)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from s2r_sysid.effects import Catalogue
from s2r_sysid.identify.priors import Prior

__all__ = ["FitOptions"]


@dataclass(frozen=True)
class FitOptions:
    """What ``fit_episodes`` fits and how (every option of the fit; the data, held-out
    episodes and the progress stream are passed on their own).

    ``fixed``: exact values (``--fix``); ``priors``: ``name -> Prior`` or ``(mean, std)``
    (``--prior``), which replace the rig metadata's for those names; ``rig_metadata``: a
    ``rig`` record that replaces the logs' (``--rig-metadata``); ``use_metadata=False``
    ignores the metadata altogether; ``start``: starting values instead of the
    regression's; ``max_windows``: an even, seeded subsample of the windows;
    ``robust=False`` skips the soft-L1 stage; ``analyse_fit=False`` skips uncertainties,
    identifiability and metrics; ``metrics=False`` skips only the metrics (the open-loop
    train and held-out RMSE, NaN in the result, and the implausible-fit check built on
    them) and keeps the uncertainties: ``diagnose`` scores its fits on its own held-out
    windows and never reads them; ``x_weight``: the weight of x's residuals against
    theta's (both first divided by their noise level).
    """

    effects: Sequence[str] | str = "all"
    fixed: Mapping[str, float] | None = None
    catalogue: Catalogue | None = None
    solver: str = "casadi"
    window_s: float = 0.5
    max_iter: int = 100
    threads: int = 2
    seed: int = 0
    start: Mapping[str, float] | None = None
    use_metadata: bool = True
    robust: bool = True
    max_windows: int | None = None
    analyse_fit: bool = True
    priors: Mapping[str, Prior | tuple[float, float]] | None = None
    rig_metadata: Mapping[str, object] | None = None
    std_method: str = "cluster"
    metrics: bool = True
    #: ``--x-weight``: x's residuals count so many times theta's, each channel's first
    #: scaled by its noise level (1: the noise levels alone weigh them)
    x_weight: float = 1.0
