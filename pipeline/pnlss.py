"""PNLSS estimation: one-step discrepancy data and per-state square-root lasso (Section III-A).

The model is the paper's eq. (6), ``x(k+1) = A_d x(k) + B_d u(k) + E^T zeta(x(k), u(k))`` in
deviation coordinates ``x_bar = x - x*``, ``u_bar = u - u*`` (``(A_d, B_d)`` from eq. (4)), and
likewise ``y_bar = C x_bar + D u_bar + E_y^T zeta_y`` where ``h`` is nonlinear. Each equation
has its own monomial library (:mod:`pipeline.structure`); its coefficients solve eq. (5),
``min ||y_k - Theta_k E_k||_2 + sigma ||E_k||_1``, with cvxpy and Clarabel.

The discrepancy of a sample ``(x_bar, u_bar)`` is ``delta_x = (x(tau) - x*(tau)) - (A_d x_bar +
B_d u_bar)`` with ``u`` held over the step, where ``x*(tau)`` is the operating point advanced one
step: ``x*`` itself at an equilibrium; at a trim whose only drifting states do not enter ``f``
(the UAS positions) it keeps the deviation model time invariant, as eq. (4) assumes.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from math import comb

import cvxpy as cp
import numpy as np
from scipy.linalg import block_diag
from scipy.stats import norm

from lftgym.envelope import Envelope
from lftgym.errors import ConfigError, EnvelopeError, SolverError, TrimError
from lftgym.integrate import rk4_step
from lftgym.linearize import jacobian, linearize
from lftgym.statespace import zoh
from lftgym.system import NonlinearSystem
from pipeline.structure import Structure, detect_structure, operating_points

#: Scaled coefficients (units: RMS of the target per unit RMS of the column) below this are zeroed:
#: the interior-point solver leaves up to ~1e-7 on coefficients the lasso sets to zero (measured
#: on the UAS: <= 5e-8, while the smallest kept ones are >= 1e-3).
ZERO_TOL = 1e-5


def monomials(zbar: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Values ``prod_i zbar_i^alpha_ji`` of each row ``alpha_j`` of ``exponents``, shape ``(..., T)``."""
    return np.prod(np.asarray(zbar)[..., None, :] ** exponents, axis=-1)


def one_step(system: NonlinearSystem, x, u, dt: float, *, tol: float = 1e-10) -> tuple[np.ndarray, int]:
    """``x(dt)`` from ``x`` with ``u`` held, over a whole batch, to an absolute accuracy ``tol``.

    The number of RK4 substeps doubles, from 4, until the results with ``s`` and ``2 s`` substeps
    agree to ``tol`` everywhere; the finer one is returned with its number of substeps.
    """
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    substeps = 4
    prev = rk4_step(system.f, x, u, dt, substeps)
    while substeps < 2**16:
        substeps *= 2
        cur = rk4_step(system.f, x, u, dt, substeps)
        if np.max(np.abs(cur - prev)) <= tol:
            return cur, substeps
        prev = cur
    raise SolverError(f"RK4 did not reach the accuracy {tol:g} with {substeps} substeps of "
                      f"dt = {dt:g}; shorten dt or relax integration_tol")


@dataclass(frozen=True)
class PolynomialModel:
    """A PNLSS model, eq. (6), in deviation coordinates about the operating point.

    ``[x_bar(k+1); y_bar(k)] = nominal [x_bar; u_bar] + [E_1^T zeta_1; ...]``: row ``k`` of the
    polynomial part is ``sum_j coefficients[k][j] * z_bar^exponents[k][j]``.

    Attributes
    ----------
    variable_names : tuple of str
        Names of ``z = [x; u]``.
    nx, nu, ny : int
    nominal : array, shape (nx + ny, nx + nu)
        ``[[A_d, B_d], [C, D]]``.
    exponents : list of int arrays, one per row, each (T_k, nx + nu)
    coefficients : list of float arrays, one per row, each (T_k,)
    x0, u0 : array
        The operating point.
    dt : float
        Sample time tau.
    """

    variable_names: tuple[str, ...]
    nx: int
    nu: int
    ny: int
    nominal: np.ndarray
    exponents: list[np.ndarray]
    coefficients: list[np.ndarray]
    x0: np.ndarray
    u0: np.ndarray
    dt: float

    def predict(self, zbar) -> np.ndarray:
        """``[x_bar(k+1); y_bar(k)]`` at ``zbar = [x_bar; u_bar]``, shape ``(..., nx + ny)``."""
        zbar = np.asarray(zbar, dtype=float)
        out = zbar @ self.nominal.T
        for k, (exps, coefs) in enumerate(zip(self.exponents, self.coefficients)):
            if coefs.size:
                out[..., k] += monomials(zbar, exps) @ coefs
        return out


@dataclass(frozen=True)
class EquationReport:
    """Fit summary of one equation.

    ``one_step_error`` is ``||x_true(k+1) - x_pnlss(k+1)|| / ||x_true(k+1)||`` over the held-out
    samples (for outputs, ``y`` in place of ``x(k+1)``), ``linear_error`` the same for the linear
    model (4) alone, and ``discrepancy_error`` the fraction ``||residual|| / ||delta_x||`` of the
    nonlinear discrepancy that the monomials leave unexplained (0 when the discrepancy is zero).
    """

    name: str
    kind: str
    library_size: int
    full_library_size: int
    nonzeros: int
    one_step_error: float
    linear_error: float
    discrepancy_error: float
    sigma: float


class PNLSS:
    """Estimate a PNLSS model (eq. (6)) of a nonlinear system over an envelope.

    Parameters
    ----------
    dt : float
        Sample time tau of the ZOH discretisation (eq. (4)).
    degree : int
        Largest monomial degree p (>= 2).
    n_samples : int
        Training samples (scrambled Halton, seeded) of the envelope.
    n_holdout : int, optional
        Held-out samples (a second Halton sequence), default ``max(n_samples // 4, 10)``.
    seed : int or None
        Seed of the training sequence; the held-out one uses ``seed + 1``.
    sigma : float or "auto"
        Weight of the l1 term in eq. (5). ``"auto"`` takes the pivotal choice of the square-root
        lasso (Belloni, Chernozhukov & Wang, 2011), ``sigma = 1.1 Phi^{-1}(1 - 0.05 / (2 T_k))``
        for a library of ``T_k`` columns scaled to unit RMS; it does not depend on the size of
        the residual, which is what makes the square-root form convenient.
    structure : Structure, optional
        The structure of f and h; detected with :func:`pipeline.structure.detect_structure` by
        default.
    override, output_override : mapping, optional
        Corrections of the detected structure (see :meth:`Structure.with_override`).
    solver : str
        cvxpy solver name (default Clarabel).
    solver_options : mapping, optional
        Passed to the solver (e.g. ``{"max_iter": 50}``).
    integration_tol : float
        Absolute accuracy of the one-step flow: RK4 substeps double until two successive
        results agree to this over the whole batch.
    sample : "envelope", "nonlinear" or sequence of str
        Which envelope variables the samples vary (the others stay at the operating point):
        all of them (default), only those that enter f or h nonlinearly (as the paper's case
        study samples omega, v and lambda but not the forces and moments), or the named ones.

    Attributes
    ----------
    structure_ : Structure
    model_ : PolynomialModel
    A_d_, B_d_, C_, D_ : array
    exponents_, coefficients_ : list of arrays
        Monomial exponents (T_k, nx + nu) and coefficients E_k of each state equation.
    output_exponents_, output_coefficients_ : list of arrays
        The same for each output equation (empty where h is linear).
    E_ : array, shape (n_p, nx)
        The block-diagonal coefficient matrix ``diag(E_1, ..., E_n)`` of eq. (6).
    report_ : list of EquationReport
        States, then the nonlinear outputs.
    substeps_ : int
        RK4 substeps used per step.
    n_holdout_ : int
        Number of held-out samples.
    timings_ : dict
        Seconds spent on ``"structure"`` (detection), ``"data"`` (checks, linearisation, sampling,
        integration) and ``"regression"`` (all equations).

    References
    ----------
    Sinha, Muniraj, Farhood, eqs. (4)-(6).
    """

    def __init__(self, *, dt: float, degree: int = 3, n_samples: int = 2000, n_holdout: int | None = None,
                 seed: int | None = 0, sigma: float | str = "auto", structure: Structure | None = None,
                 override: Mapping | None = None, output_override: Mapping | None = None,
                 solver: str = "CLARABEL", solver_options: Mapping | None = None,
                 integration_tol: float = 1e-10, sample: str | Sequence[str] = "envelope") -> None:
        self.dt = dt
        self.degree = degree
        self.n_samples = n_samples
        self.n_holdout = n_holdout
        self.seed = seed
        self.sigma = sigma
        self.structure = structure
        self.override = override
        self.output_override = output_override
        self.solver = solver
        self.solver_options = solver_options
        self.integration_tol = integration_tol
        self.sample = sample

    # ------------------------------------------------------------------ settings and data
    def _check_settings(self) -> None:
        if not (isinstance(self.dt, (int, float)) and np.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"dt must be a positive sample time in seconds, got {self.dt!r}")
        if not isinstance(self.degree, (int, np.integer)) or self.degree < 2:
            raise ConfigError(f"the monomial degree p must be an integer >= 2 (monomials of degree "
                              f"2..p model the nonlinearity), got {self.degree!r}")
        if not isinstance(self.n_samples, (int, np.integer)) or self.n_samples < 2:
            raise ConfigError(f"n_samples must be an integer >= 2, got {self.n_samples!r}")
        if self.n_holdout is not None and (not isinstance(self.n_holdout, (int, np.integer))
                                           or self.n_holdout < 1):
            raise ConfigError(f"n_holdout must be a positive integer or None, got {self.n_holdout!r}")
        if not (self.sigma == "auto" or (isinstance(self.sigma, (int, float)) and self.sigma >= 0)):
            raise ConfigError(f"sigma must be 'auto' or a non-negative number, got {self.sigma!r}")
        if self.solver not in cp.installed_solvers():
            raise ConfigError(f"solver {self.solver!r} is not installed; choose one of "
                              f"{cp.installed_solvers()}")

    @staticmethod
    def _check_envelope(system: NonlinearSystem, envelope: Envelope, z0: np.ndarray,
                        structure: Structure) -> None:
        names = system.variable_names
        unknown = [v for v in envelope.names if v not in names]
        if unknown:
            raise EnvelopeError(f"the envelope names unknown variable(s) {unknown}; the system's "
                                f"variables are {list(names)}")
        z_env = envelope.select(z0, names)
        if not envelope.contains(z_env):
            out = [f"{n} = {z:g} not in [{lo:g}, {hi:g}]" for n, z, lo, hi in
                   zip(envelope.names, z_env, envelope.lower, envelope.upper) if not lo <= z <= hi]
            raise EnvelopeError(f"the envelope does not contain the operating point: {'; '.join(out)}; "
                                "widen the envelope or choose another operating point")
        missing = [v for v in structure.nonlinear_variables() if v not in envelope.names]
        if missing:
            raise EnvelopeError(f"variable(s) {missing} enter the system nonlinearly but the envelope "
                                "does not bound them; add them to the envelope")

    def _sampled_box(self, envelope: Envelope, structure: Structure) -> Envelope:
        if isinstance(self.sample, str) and self.sample == "envelope":
            return envelope
        if isinstance(self.sample, str) and self.sample == "nonlinear":
            names = [v for v in envelope.names if v in structure.nonlinear_variables()]
        elif isinstance(self.sample, str):
            raise ConfigError(f"sample must be 'envelope', 'nonlinear' or a list of names, "
                              f"got {self.sample!r}")
        else:
            names = list(self.sample)
            unknown = [v for v in names if v not in envelope.names]
            if unknown:
                raise ConfigError(f"sample names variable(s) {unknown} that the envelope does not "
                                  f"bound; the envelope has {list(envelope.names)}")
        if not names:
            raise ConfigError("no envelope variable is left to sample; the model is linear in the "
                              "envelope, or give sample='envelope'")
        return envelope.subset(names)

    @staticmethod
    def _check_time_invariance(system: NonlinearSystem, z0: np.ndarray) -> None:
        """Deviations from the trim trajectory are time invariant if no drifting state enters f."""
        n = system.n
        fz = np.asarray(system.f(z0[:n], z0[n:]), dtype=float)
        jac = jacobian(lambda z: system.f(z[..., :n], z[..., n:]), z0)
        drifting = np.abs(fz) > 1e-8 * max(1.0, np.max(np.abs(z0)))
        enters = np.any(jac[:, :n] != 0.0, axis=0)
        bad = [system.state_names[i] for i in np.flatnonzero(drifting & enters)]
        if bad:
            raise TrimError(f"the operating point is not a trim: state(s) {bad} drift "
                            f"(f = {fz[drifting & enters]}) and enter f; choose an equilibrium, or a "
                            "trim where only states that f does not depend on (e.g. positions) move")

    # ------------------------------------------------------------------ regression
    def _solve(self, theta: np.ndarray, target: np.ndarray, name: str) -> tuple[np.ndarray, float]:
        """Square-root lasso (eq. (5)) on unit-RMS columns and target; returns E_k and sigma."""
        n_rows, n_cols = theta.shape
        col = np.sqrt(np.mean(theta**2, axis=0))
        col = np.where(col > 0, col, 1.0)
        y_scale = np.sqrt(np.mean(target**2))
        sigma = (1.1 * norm.ppf(1.0 - 0.05 / (2.0 * n_cols)) if self.sigma == "auto"
                 else float(self.sigma))
        if y_scale == 0.0:
            return np.zeros(n_cols), sigma
        xs, ys = theta / col, target / y_scale
        b = cp.Variable(n_cols)
        problem = cp.Problem(cp.Minimize(cp.norm(ys - xs @ b, 2) + sigma * cp.norm1(b)))
        try:
            with warnings.catch_warnings():       # an inaccurate solve raises below, with its status
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=self.solver, **dict(self.solver_options or {}))
        except cp.error.SolverError as exc:
            raise SolverError(f"the regression of equation {name!r} failed in {self.solver}: {exc}; "
                              "check solver_options (e.g. raise max_iter)") from exc
        if problem.status != cp.OPTIMAL or b.value is None:
            raise SolverError(f"the regression of equation {name!r} was not solved: {self.solver} "
                              f"returned status {problem.status!r}; raise the iteration limit in "
                              "solver_options, or try another solver")
        coef = np.where(np.abs(b.value) > ZERO_TOL, b.value, 0.0)
        return coef * y_scale / col, sigma

    def _fit_rows(self, names, kind, structure, zbar, target, zbar_v, target_v, value_v):
        nz = zbar.shape[-1]
        full = comb(nz + self.degree, self.degree) - 1 - nz
        exps_all, coefs_all, reports = [], [], []
        for k, name in enumerate(names):
            exps = structure.library(name, self.degree, output=(kind == "output"))
            library_size = exps.shape[0]
            coefs, sigma = np.zeros(0), 0.0
            if library_size:
                coefs, sigma = self._solve(monomials(zbar, exps), target[:, k], name)
                exps, coefs = exps[coefs != 0.0], coefs[coefs != 0.0]
            resid = target_v[:, k] - (monomials(zbar_v, exps) @ coefs if coefs.size else 0.0)
            err, disc, size = (np.linalg.norm(v) for v in (resid, target_v[:, k], value_v[:, k]))
            exps_all.append(exps)
            coefs_all.append(coefs)
            reports.append(EquationReport(
                name=name, kind=kind, library_size=int(library_size), full_library_size=full,
                nonzeros=int(coefs.size), one_step_error=float(err / size) if size > 0 else 0.0,
                linear_error=float(disc / size) if size > 0 else 0.0,
                discrepancy_error=float(err / disc) if disc > 0 else 0.0, sigma=float(sigma)))
        return exps_all, coefs_all, reports

    # ------------------------------------------------------------------ fit
    def fit(self, system: NonlinearSystem, envelope: Envelope, x0, u0) -> PNLSS:
        """Sample the envelope, compute the one-step discrepancies and fit every equation.

        Parameters
        ----------
        system : NonlinearSystem
        envelope : Envelope
            Box of absolute values of a subset of ``z = [x; u]``; the other variables stay at
            their operating-point values (they must not enter f or h nonlinearly).
        x0, u0 : array
            The operating point (an equilibrium, or a trim whose drifting states do not enter f).

        Raises
        ------
        ConfigError
            On a bad setting (e.g. degree < 2) or a structure override naming unknown variables.
        EnvelopeError
            If the envelope does not contain the operating point, names unknown variables, or
            leaves a nonlinear variable unbounded.
        SolverError
            If a regression is not solved (the solver's status is in the message).
        """
        self._check_settings()
        start = time.perf_counter()
        x0, u0 = system.check_point(x0, u0)
        n, nu = system.n, system.nu
        z0 = np.concatenate([x0, u0])
        structure = self.structure
        if structure is None:
            structure = detect_structure(system, envelope, x0, u0, seed=self.seed)
        structure_time = time.perf_counter() - start
        if self.override is not None:
            structure = structure.with_override(self.override)
        if self.output_override is not None:
            structure = structure.with_override(self.output_override, outputs=True)
        if structure.variable_names != system.variable_names:
            raise ConfigError(f"the structure is over {structure.variable_names}, the system's "
                              f"variables are {system.variable_names}")
        self._check_envelope(system, envelope, z0, structure)
        self._check_time_invariance(system, z0)

        lin = linearize(system, x0, u0)
        A_d, B_d = zoh(lin.A, lin.B, self.dt)
        n_hold = max(self.n_samples // 4, 10) if self.n_holdout is None else self.n_holdout
        seed_v = None if self.seed is None else self.seed + 1
        box = self._sampled_box(envelope, structure)
        z = operating_points(box, system.variable_names, z0, np.concatenate(
            [box.halton(self.n_samples, seed=self.seed), box.halton(n_hold, seed=seed_v)]))
        z_all = np.concatenate([z0[None], z])
        x_next, substeps = one_step(system, z_all[:, :n], z_all[:, n:], self.dt, tol=self.integration_tol)
        zbar = z - z0
        xbar_next = x_next[1:] - x_next[0]           # deviation from the trim trajectory
        delta_x = xbar_next - (zbar[:, :n] @ A_d.T + zbar[:, n:] @ B_d.T)
        nonlinear_h = any(eq.nonlinear for eq in structure.outputs.values())
        if nonlinear_h:
            y_all = np.asarray(system.h(z_all[:, :n], z_all[:, n:]), dtype=float)
            ybar = y_all[1:] - y_all[0]
            delta_y = ybar - (zbar[:, :n] @ lin.C.T + zbar[:, n:] @ lin.D.T)
        data_time = time.perf_counter() - start - structure_time

        tr, va = slice(0, self.n_samples), slice(self.n_samples, None)
        start = time.perf_counter()
        exps, coefs, reports = self._fit_rows(system.state_names, "state", structure, zbar[tr],
                                              delta_x[tr], zbar[va], delta_x[va], xbar_next[va])
        if nonlinear_h:
            out_exps, out_coefs, out_reports = self._fit_rows(
                system.output_names, "output", structure, zbar[tr], delta_y[tr], zbar[va],
                delta_y[va], ybar[va])
            reports += [r for r, eq in zip(out_reports, structure.outputs.values()) if eq.nonlinear]
        else:
            out_exps = [np.zeros((0, n + nu), dtype=int) for _ in range(system.ny)]
            out_coefs = [np.zeros(0) for _ in range(system.ny)]
        regression_time = time.perf_counter() - start

        self.structure_ = structure
        self.A_d_, self.B_d_, self.C_, self.D_ = A_d, B_d, lin.C, lin.D
        self.exponents_, self.coefficients_ = exps, coefs
        self.output_exponents_, self.output_coefficients_ = out_exps, out_coefs
        self.E_ = block_diag(*[c[:, None] for c in coefs]) if sum(c.size for c in coefs) else \
            np.zeros((0, n))
        self.report_ = reports
        self.substeps_ = substeps
        self.n_holdout_ = n_hold
        self.timings_ = {"structure": structure_time, "data": data_time, "regression": regression_time}
        self.model_ = PolynomialModel(
            variable_names=system.variable_names, nx=n, nu=nu, ny=system.ny,
            nominal=np.block([[A_d, B_d], [lin.C, lin.D]]), exponents=exps + out_exps,
            coefficients=coefs + out_coefs, x0=x0, u0=u0, dt=float(self.dt))
        return self

    def format_report(self) -> str:
        """A table of the per-equation fit summary."""
        lines = [f"{'eq':>8} {'kind':>6} {'lib':>5} {'full':>6} {'nnz':>4} {'one-step':>10} "
                 f"{'linear':>10} {'unexpl.':>9}"]
        for r in self.report_:
            lines.append(f"{r.name:>8} {r.kind:>6} {r.library_size:5d} {r.full_library_size:6d} "
                         f"{r.nonzeros:4d} {r.one_step_error:10.3e} {r.linear_error:10.3e} "
                         f"{r.discrepancy_error:9.3e}")
        return "\n".join(lines)

