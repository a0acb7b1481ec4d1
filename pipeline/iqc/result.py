"""The outcome of an IQC analysis (:class:`IQCResult`) and the results of a route that stopped
before a verified point."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.iqc.whole_circle import BACKOFF_LIMIT


@dataclass
class IQCResult:
    """Outcome of :func:`pipeline.iqc.analysis.analyze`.

    Attributes
    ----------
    gamma : float or None
        The verified upper bound on the robust l2 gain; ``inf`` for an unstable nominal; None
        when nothing was verified (infeasible, solver failure, certificate check failed).
    verified : bool
        True only when the certificate was checked numerically (see :mod:`pipeline.iqc.analysis`).
    status : str
        ``"verified"``, ``"unstable nominal"``, ``"infeasible"``, ``"unverified"`` or ``"solver error"``.
    solver_status : str
        cvxpy's status of the last solve.
    gamma_solver : float or None
        ``sqrt(gamma^2)`` as returned by the solver, before verification.
    max_eig : float or None
        Largest eigenvalue of the LMI at the verified point (KYP route), or of
        ``Lambda(0)`` (frequency route).
    assembly_time, solve_time, verify_time : float
        Seconds: building the problem (numpy and cvxpy compilation), the solver's own time
        (all solves), and the certificate checks.
    lmi_dim : int
        Size of the KYP LMI (augmented states plus free inputs), or of each grid LMI (free
        inputs, complex Hermitian) for the frequency route.
    n_variables : int
        Number of scalar decision variables of the (last) SDP.
    backoff : float
        The ``t`` of the verified point, ``gamma2 = gamma2_solver (1 + t) + t`` in the normalised
        gamma^2: at most :data:`~pipeline.iqc.whole_circle.BACKOFF_LIMIT` unless the refinement ended without one that
        holds (see ``grid``).
    ipm_iterations : int
        Newton iterations of the IPM over every solve of every round (frequency route with
        ``solver="IPM"``; 0 otherwise).
    multipliers : dict
        Per block or signal name, the multiplier matrices found (``D``, ``G``, ``D2``, ``G2``,
        ``X``, ``x``), made exactly feasible, of the problem with the outputs divided by
        ``output_scale`` (as is ``max_eig``).
    output_scale : float
        The factor the performance outputs were divided by before solving
        (:func:`~pipeline.iqc.analysis.performance_scale`); ``gamma`` and ``gamma_solver`` are in the original units.
    coupling : tuple of str
        The coupled multipliers the analysis added (``analyze(coupled=...)``; names
        ``coupled:<blocks>`` and ``coupled-rates:<blocks>``, also keys of ``multipliers``); empty
        when it used the per-block multipliers only.
    """

    gamma: float | None
    verified: bool
    status: str
    solver: str
    method: str
    solver_status: str = ""
    gamma_solver: float | None = None
    max_eig: float | None = None
    assembly_time: float = 0.0
    solve_time: float = 0.0
    verify_time: float = 0.0
    lmi_dim: int = 0
    n_variables: int = 0
    n_frequencies: int = 0
    backoff: float = 0.0
    ipm_iterations: int = 0
    multipliers: dict = field(default_factory=dict)
    message: str = ""
    output_scale: float = 1.0
    coupling: tuple[str, ...] = ()

    @property
    def multiplier(self) -> str:
        """Which multiplier certified gamma, in words: ``"per-block"`` or ``"per-block + coupled:..."``."""
        return " + ".join(("per-block", *self.coupling))

    @property
    def above_grid_solution(self) -> bool:
        """Verified only with a back-off beyond :data:`~pipeline.iqc.whole_circle.BACKOFF_LIMIT`: a
        gamma looser than its grid solution (the refinement ended before one held at the round's
        back-offs)."""
        return self.verified and self.backoff > BACKOFF_LIMIT

    def summary(self) -> dict:
        """The entry a study reports: gamma, verified, status, message, LMI size, the grid
        solution's gamma (``gamma_grid``), the back-off, :attr:`above_grid_solution` and :attr:`multiplier`."""
        return {"gamma": self.gamma, "verified": self.verified, "status": self.status,
                "message": self.message, "lmi_dim": self.lmi_dim, "gamma_grid": self.gamma_solver,
                "backoff": self.backoff, "above_grid_solution": self.above_grid_solution,
                "multiplier": self.multiplier}


def finish_result(nvar: int, aug, status, msg, t_build, t_solve, base, **extra) -> IQCResult:
    """The result of a route before (or without) a verified point: gamma None, not verified; the
    routes fill in what they verified."""
    # the frequency route's LMIs are nU x nU (complex), the KYP LMI is (nX + nU) x (nX + nU)
    dim = aug.sig.nU if base["method"] == "frequency" else aug.dim
    return IQCResult(gamma=None, verified=False, status=status, solver_status=status if not msg else msg,
                     assembly_time=t_build, solve_time=t_solve, lmi_dim=dim, n_variables=nvar,
                     message=msg, **base, **extra)


def failure_status(status: str) -> str:
    """The result status of a solve that returned no point: "infeasible" or "solver error"."""
    return "infeasible" if status in ("infeasible", "infeasible_inaccurate") else "solver error"
