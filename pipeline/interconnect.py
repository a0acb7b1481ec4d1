"""Interconnections of LFTs with LTI systems: the closed-loop LFT that the IQC analysis sees.

The EOM's LFT (states x1, Delta channels, input u_bar, output y = x_bar) is closed with the rest of
the loop, an LTI system (states x2, inputs [y; d], output u_bar): the result is an LFT from the
disturbance d to the performance output with the same Delta blocks (the paper's Fig. 3 with the
EOM replaced by its LFT). :func:`add_error_block` then appends the norm-bounded Delta_E of
Fig. 2b, a map from d added to the performance output.
"""

from __future__ import annotations

import numpy as np

from lftgym.errors import ShapeError
from lftgym.lft import LFT
from lftgym.statespace import StateSpace


def feedback(lft: LFT, rest: StateSpace, *, performance=None) -> LFT:
    """Close ``lft`` (input u, output y) with ``rest`` (inputs [y; d], output u).

    Parameters
    ----------
    lft : LFT
        The uncertain part, e.g. the EOM's LFT with ``nu`` inputs and ``ny`` outputs.
    rest : StateSpace
        Discrete LTI system with ``lft.ny + nd`` inputs (first the LFT's outputs, then the
        exogenous d) and ``lft.nu`` outputs (the LFT's inputs).
    performance : array, optional
        Matrix selecting the closed loop's outputs from the LFT's output y (default: all of y).

    Returns
    -------
    LFT
        States ``[x1; x2]``, the same Delta blocks, input d, output ``performance @ y``.
    """
    if rest.dt is None:
        raise ShapeError("the rest of the loop must be a discrete-time StateSpace")
    if lft.dt is not None and not np.isclose(lft.dt, rest.dt):
        raise ShapeError(f"sample times differ: LFT {lft.dt}, rest {rest.dt}")
    nd = rest.nu - lft.ny
    if rest.ny != lft.nu or nd < 0:
        raise ShapeError(f"the rest must map [y ({lft.ny}); d] to u ({lft.nu}); "
                         f"it has {rest.nu} inputs and {rest.ny} outputs")
    g = lft.partition()
    n1, n2, nw = lft.nx, rest.n, lft.size
    br1, brd = rest.B[:, :lft.ny], rest.B[:, lft.ny:]
    dr1, drd = rest.D[:, :lft.ny], rest.D[:, lft.ny:]
    # Columns of the closed loop: [x1, x2, vartheta, d].
    cols = n1 + n2 + nw + nd
    y_free = np.hstack([g["yx"], np.zeros((lft.ny, n2)), g["yw"], np.zeros((lft.ny, nd))])
    loop = np.eye(lft.nu) - dr1 @ g["yu"]
    try:
        u_map = np.linalg.solve(loop, dr1 @ y_free + np.hstack([np.zeros((lft.nu, n1)), rest.C,
                                                               np.zeros((lft.nu, nw)), drd]))
    except np.linalg.LinAlgError as exc:
        raise ShapeError("the interconnection is not well posed: I - D_rest D_lft is singular") from exc
    y_map = y_free + g["yu"] @ u_map
    x1_next = np.hstack([g["xx"], np.zeros((n1, n2)), g["xw"], np.zeros((n1, nd))]) + g["xu"] @ u_map
    x2_next = np.hstack([np.zeros((n2, n1)), rest.A, np.zeros((n2, nw)), brd]) + br1 @ y_map
    phi = np.hstack([g["wx"], np.zeros((nw, n2)), g["ww"], np.zeros((nw, nd))]) + g["wu"] @ u_map
    sel = np.eye(lft.ny) if performance is None else np.asarray(performance, dtype=float)
    if sel.ndim != 2 or sel.shape[1] != lft.ny:
        raise ShapeError(f"performance must have {lft.ny} columns, got shape {sel.shape}")
    G = np.vstack([x1_next, x2_next, phi, sel @ y_map])
    assert G.shape[1] == cols
    return LFT(G, n1 + n2, lft.block_sizes, nd, sel.shape[0], dt=rest.dt)


def add_error_block(lft: LFT, name: str = "E") -> LFT:
    """Append the dynamic uncertainty Delta_E of Fig. 2b: ``y = y_model + Delta_E d``.

    Delta_E maps the ``nu`` inputs to the ``ny`` outputs. LFT blocks are square, so the block has
    size ``max(nu, ny)`` with zero padding (rows or columns of Delta_E that do not exist are not
    connected), which leaves its induced norm unchanged.
    """
    if name in lft.block_sizes:
        raise ShapeError(f"the LFT already has a block named {name!r}")
    g = lft.partition()
    nx, nw, nu, ny = lft.nx, lft.size, lft.nu, lft.ny
    r = max(nu, ny)
    into = np.zeros((r, nu))
    into[:nu, :nu] = np.eye(nu)              # varphi_E = d (padded)
    out = np.zeros((ny, r))
    out[:ny, :ny] = np.eye(ny)               # y += vartheta_E (first ny rows)
    G = np.block([
        [g["xx"], g["xw"], np.zeros((nx, r)), g["xu"]],
        [g["wx"], g["ww"], np.zeros((nw, r)), g["wu"]],
        [np.zeros((r, nx)), np.zeros((r, nw)), np.zeros((r, r)), into],
        [g["yx"], g["yw"], out, g["yu"]],
    ])
    return LFT(G, nx, {**lft.block_sizes, name: r}, nu, ny, dt=lft.dt)
