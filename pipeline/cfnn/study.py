"""The parameter-reduction study (the paper's Section VI-2, Table I): CFNN and PCA for m = 1 .. l-1.

For the UAS EOM: PNLSS model (eq. (6)) and its LPV form with ``v`` factored out first (so
``rho = [p, q, r, phi, theta, psi]``), training data from closed-loop flights of the case study
(``z_bar = [x_bar; u_bar]`` samples; flights that diverge or leave the default envelope are
dropped), then for each m the CFNN (eq. (13)), the PCA baseline on the same split, and the Delta
size of the reduced LFT. :func:`reduce_on_runs` is the same comparison at one m on the coverage
runs, the CFNN stage of ``python -m pipeline``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from lftgym.errors import ConfigError
from lftgym.polylpv import PolyLPV
from lftgym.systems.uas import eom, trim
from lftgym.systems.uas.closed_loop import ClosedLoop
from lftgym.systems.uas.envelope import default_envelope, flight_variables
from lftgym.systems.uas.reference import relative_state
from pipeline.cfnn.pca import PCAReduction
from pipeline.cfnn.training import CFNN
from pipeline.lft import realize as realize_lft
from pipeline.lpv import LPVFactorization
from pipeline.pnlss import PNLSS

log = logging.getLogger("lftgym.pipeline")


@dataclass(frozen=True)
class Case:
    """An LPV system with its fixed layer W1 and the z_bar trajectories to train on."""

    name: str
    lpv: PolyLPV
    W1: np.ndarray
    trajectories: np.ndarray
    full_delta_size: int
    seconds: float


@dataclass(frozen=True)
class StudyRow:
    """One row of the study (the JSON keys)."""

    m: int
    train_loss: float
    val_loss: float
    pca_val_loss: float
    delta_size: int | None
    seconds: float
    pca_train_loss: float
    pca_delta_size: int | None
    affine_pca_val_loss: float
    epochs: int
    best_epoch: int
    mu_bounds: list
    dmu_bound: list


def uas_flights(*, n_flights: int, duration: float, seed: int = 0) -> tuple[np.ndarray, dict]:
    """Closed-loop flights of the UAS for the CFNN's data set, as z_bar trajectories.

    Half the flights in light, half in moderate turbulence; each with a random horizontal steady
    wind up to 3 m/s, a flight-path-angle history with control points in [-10, 10] deg (ending
    level) and a heading history that random-walks by up to 45 deg per control point within
    [-90, 90] deg. Flights that diverge or leave the default envelope are dropped. The states are
    relative to the path (:func:`lftgym.systems.uas.reference.relative_state`; H bounds the heading
    relative to the reference's).

    Returns
    -------
    z : array, shape (kept, steps, 18)
        ``[x_bar; u_bar]`` histories, ``x_bar`` relative to the path.
    info : dict
        ``flights``, ``kept``, ``seconds``.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    deg, n_points = np.pi / 180.0, 6
    envelope = default_envelope()
    kept = []
    for k, turbulence in enumerate(("light", "moderate")):
        n = n_flights // 2 + (k == 0) * (n_flights % 2)
        if n == 0:
            continue
        fpa = np.concatenate([np.zeros((n, 1)), rng.uniform(-10, 10, (n, n_points - 2)),
                              np.zeros((n, 1))], axis=1) * deg
        steps = rng.uniform(-45, 45, (n, n_points - 1))
        heading = np.zeros((n, n_points))
        for j in range(1, n_points):
            heading[:, j] = np.clip(heading[:, j - 1] + steps[:, j - 1], -90, 90)
        direction, speed = rng.uniform(0, 2 * np.pi, n), 3.0 * np.sqrt(rng.uniform(0, 1, n))
        wind = np.stack([speed * np.cos(direction), speed * np.sin(direction), np.zeros(n)], axis=1)
        loop = ClosedLoop(turbulence=turbulence)
        flight = loop.simulate(steady_wind=wind, fpa_points=fpa, heading_points=heading * deg,
                               duration=duration, seed=int(rng.integers(2**31)))
        x_rel = relative_state(flight.x_bar, flight.tracking_error)
        inside = envelope.contains(flight_variables(loop, x_rel, flight.u_bar)).all(axis=1)
        ok = inside & ~flight.diverged
        kept.append(np.concatenate([x_rel, flight.u_bar], axis=-1)[ok])
    z = np.concatenate(kept, axis=0)
    return z, {"flights": int(n_flights), "kept": int(z.shape[0]), "seconds": time.perf_counter() - start}


def uas_case(*, n_flights: int, duration: float, pnlss_samples: int = 2000, seed: int = 0,
             ms: Sequence[int] | None = None, log: Callable[[str], None] | None = None) -> Case:
    """The UAS EOM case: PNLSS (degree 3), LPV with v first, flights for the data set.

    ``ms`` (reduced sizes to be trained) are checked against l once the LPV model is known,
    before the flights; ``log`` receives a line as each step of the set-up starts.

    Raises
    ------
    ConfigError
        If a size in ``ms`` is not in 1 .. l-1.
    """
    say = log or (lambda line: None)
    start = time.perf_counter()
    condition = trim(25.0)
    say(f"set-up: PNLSS of the UAS EOM ({pnlss_samples} samples, degree 3) ...")
    pnlss = PNLSS(dt=0.02, degree=3, n_samples=pnlss_samples, seed=seed).fit(
        eom(), default_envelope(), condition.x, condition.u)
    factor = LPVFactorization(order=["u", "v", "w"]).fit(pnlss.model_)
    check_sizes(ms, factor.lpv_.n_params)
    say(f"set-up: LPV with l = {factor.lpv_.n_params} parameters {list(factor.lpv_.param_names)} after "
        f"{time.perf_counter() - start:.1f} s; flying {n_flights} closed-loop flights of {duration:g} s ...")
    z, info = uas_flights(n_flights=n_flights, duration=duration, seed=seed)
    say(f"set-up: {info['kept']} of {n_flights} flights kept (the others diverged or left the envelope), "
        f"{time.perf_counter() - start:.1f} s in all")
    return Case("uas-eom", factor.lpv_, factor.scheduling_matrix_, z, realize_lft(factor.lpv_).size,
                time.perf_counter() - start)


def check_sizes(ms: Sequence[int] | None, l: int) -> None:
    """Raise :class:`ConfigError` unless every reduced size in ``ms`` lies in 1 .. l-1."""
    bad = [m for m in ms or () if not 1 <= m < l]
    if bad:
        raise ConfigError(f"reduced sizes {bad} are out of range: m must lie in 1 .. l-1 = {l - 1} "
                          f"(the LPV model has l = {l} parameters)")


def run_study(case: Case, *, ms: Sequence[int] | None = None, realize: bool = True,
              log: Callable[[str], None] | None = None, **cfnn_options) -> list[StudyRow]:
    """CFNN and PCA for each m (default 1 .. l-1, largest first), with reduced LFT sizes.

    ``cfnn_options`` go to :class:`~pipeline.cfnn.training.CFNN` (``m`` excepted); the PCA
    (exact at trim, the CFNN's start) and the affine PCA beside it use the same ``val_fraction``
    and ``seed``, hence the same split. ``log`` receives a line per m.
    """
    l = case.lpv.n_params
    check_sizes(ms, l)
    ms = list(range(l - 1, 0, -1)) if ms is None else [int(m) for m in ms]
    if "m" in cfnn_options:
        raise ConfigError("pass the reduced sizes as ms=[...], not m")
    split = {k: cfnn_options[k] for k in ("val_fraction", "seed") if k in cfnn_options}
    rows = []
    for m in ms:
        cfnn = CFNN(m=m, **cfnn_options).fit(case.lpv, case.W1, case.trajectories)
        pca = PCAReduction(m=m, **split).fit(case.lpv, case.W1, case.trajectories)
        affine = PCAReduction(m=m, trim_exact=False, **split).fit(case.lpv, case.W1, case.trajectories)
        reduced = cfnn.reduce(trajectories=case.trajectories, realize=realize)
        pca_size = pca.reduce(realize=True).delta_size if realize else None
        rows.append(StudyRow(m=m, train_loss=cfnn.train_loss_, val_loss=cfnn.val_loss_,
                             pca_val_loss=pca.val_loss_, delta_size=reduced.delta_size,
                             seconds=cfnn.seconds_, pca_train_loss=pca.train_loss_,
                             pca_delta_size=pca_size, affine_pca_val_loss=affine.val_loss_,
                             epochs=len(cfnn.history_) - 1,
                             best_epoch=cfnn.best_epoch_, mu_bounds=reduced.mu_bounds.tolist(),
                             dmu_bound=reduced.dmu_bound.tolist()))
        if log is not None:
            log(f"m = {m}: V_L {cfnn.val_loss_:.4e} (PCA {pca.val_loss_:.4e}, affine PCA "
                f"{affine.val_loss_:.4e}), Delta "
                f"{reduced.delta_size}, {len(cfnn.history_) - 1} epochs in {cfnn.seconds_:.1f} s")
    return rows


def format_table(case: Case, rows: Sequence[StudyRow]) -> str:
    """The study as a text table (losses are the data term of eq. (13); PCA exact at trim, as the
    CFNN, and the affine PCA beside it)."""
    n = case.trajectories.shape[0] * case.trajectories.shape[1]
    lines = [f"{case.name}: l = {case.lpv.n_params} parameters {list(case.lpv.param_names)}, "
             f"full Delta size {case.full_delta_size}, {n} samples "
             f"({case.trajectories.shape[0]} trajectories); setup {case.seconds:.1f} s",
             f"{'m':>3} {'T_L':>11} {'V_L':>11} {'PCA V_L':>11} {'V_L/PCA':>8} {'affine PCA':>11} "
             f"{'Delta':>6} {'PCA Delta':>9} {'epochs':>6} {'time s':>7}"]
    for r in rows:
        lines.append(f"{r.m:>3} {r.train_loss:>11.4e} {r.val_loss:>11.4e} {r.pca_val_loss:>11.4e} "
                     f"{r.val_loss / r.pca_val_loss:>8.3f} {r.affine_pca_val_loss:>11.4e} {r.delta_size!s:>6} "
                     f"{r.pca_delta_size!s:>9} {r.epochs:>6} {r.seconds:>7.1f}")
    return "\n".join(lines)


def rows_as_dicts(rows: Sequence[StudyRow]) -> list[dict]:
    """The rows as JSON-ready dictionaries."""
    return [asdict(r) for r in rows]


def reduce_on_runs(lpv: PolyLPV, W1, runs: Sequence[np.ndarray], *, m: int, dt: float, epochs: int,
                   patience: int, lr: float, sigma_bar: float, batch_size: int, val_fraction: float,
                   max_seconds: float | None, seed: int | None) -> dict:
    """CFNN (trim-exact, started from PCA, early stopping on held-out runs) and PCA reductions to m.

    The study's CFNN stage: the reductions on the same split of ``runs`` (whole runs held out,
    ``val_fraction`` of the samples), the minibatch no larger than the training set, the CFNN's
    reduced LPV realised as an LFT with sample time ``dt``, the PCA's (exact at trim, the CFNN's
    start) for its Delta size; the affine PCA's losses beside them (not exact at trim).

    Parameters
    ----------
    lpv : PolyLPV
        The l-parameter system.
    W1 : array (l, n + nu)
        Its scheduling matrix, ``rho = W1 z_bar`` (eq. (10)).
    runs : sequence of arrays (n_i, n + nu)
        ``z_bar`` samples of each selected run.
    m : int
        Reduced size.
    dt : float
        Sample time of the reduced LFT.
    epochs, patience, lr, sigma_bar, batch_size, val_fraction, max_seconds, seed
        The CFNN's settings (:class:`~pipeline.cfnn.training.CFNN`; ``max_epochs = epochs``).

    Returns
    -------
    dict
        Losses, Delta sizes, epochs, how training stopped, its history and seconds, and under
        ``"reduced"`` the CFNN's reduced LPV, encoder and LFT.
    """
    torch.set_num_threads(1)
    data = np.concatenate(runs, axis=0)
    groups = np.repeat(np.arange(len(runs)), [len(r) for r in runs])
    net = CFNN(m=m, max_epochs=epochs, patience=patience, lr=lr, sigma_bar=sigma_bar,
               batch_size=min(batch_size, max(1, int(data.shape[0] * (1 - val_fraction)) - 1)),
               val_fraction=val_fraction, max_seconds=max_seconds, seed=seed
               ).fit(lpv, W1, data, groups=groups)
    log.info("cfnn m=%d: stopped %s after %d epochs (best %d), validation on held-out %s", m,
             net.stopped_, len(net.history_) - 1, net.best_epoch_, net.split_)
    pca = PCAReduction(m=m, val_fraction=val_fraction, seed=seed).fit(lpv, W1, data, groups=groups)
    affine = PCAReduction(m=m, val_fraction=val_fraction, seed=seed, trim_exact=False).fit(lpv, W1, data,
                                                                                          groups=groups)
    red = net.reduce(realize=False)
    lft = realize_lft(red.lpv, dt=dt)
    pca_lft = realize_lft(pca.reduce().lpv)
    return {"m": m, "train_loss": net.train_loss_, "val_loss": net.val_loss_,
            "pca_train_loss": pca.train_loss_, "pca_val_loss": pca.val_loss_,
            "affine_pca_train_loss": affine.train_loss_, "affine_pca_val_loss": affine.val_loss_,
            "delta_size": lft.size,
            "pca_delta_size": pca_lft.size, "epochs": len(net.history_) - 1, "best_epoch": net.best_epoch_,
            "stopped": net.stopped_, "validation": net.split_, "seconds": net.seconds_, "history": net.history_,
            "reduced": {"lpv": red.lpv, "encoder": red.encoder, "lft": lft}}
