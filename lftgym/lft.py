"""LFT systems, the paper's eq. (2): a nominal LTI G in feedback with Delta = diag(rho_i I_ri)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from lftgym._checks import as_finite_array, check_integer, check_number
from lftgym.errors import ShapeError


class LFT:
    """An LFT ``(G, Delta)`` with Delta block diagonal, ``Delta = diag(rho_i I_{r_i})``.

    ``G`` maps ``[x(k); vartheta(k); u(k)]`` to ``[x(k+1); varphi(k); y(k)]`` and
    ``vartheta = Delta varphi`` closes the loop (eq. (2)).

    Parameters
    ----------
    G : array, shape (nx + nw + ny, nx + nw + nu)
    nx : int
        Number of states.
    blocks : mapping of str to int
        Delta block names (usually the parameter names) and their sizes r_i, in Delta's order.
    nu, ny : int
        Numbers of inputs and outputs.
    dt : float or None
        Sample time (None: a continuous-time LFT).
    """

    def __init__(self, G, nx: int, blocks: Mapping[str, int], nu: int, ny: int,
                 dt: float | None = None) -> None:
        if not isinstance(blocks, Mapping):
            raise ShapeError(f"blocks must map each Delta block's name to its size, got {type(blocks).__name__}")
        self.block_sizes = {str(k): check_integer(v, f"the size of block {k!r}", low=0) for k, v in blocks.items()}
        self.nx, self.nu, self.ny = (check_integer(v, name, low=0) for v, name in ((nx, "nx"), (nu, "nu"), (ny, "ny")))
        self.dt = None if dt is None else check_number(dt, "dt", low=0.0, open_low=True)
        nw = self.size
        G = as_finite_array(G, "G", ndim=2)
        if G.shape != (self.nx + nw + self.ny, self.nx + nw + self.nu):
            raise ShapeError(f"G must have shape (nx + nw + ny, nx + nw + nu) = "
                             f"({self.nx + nw + self.ny}, {self.nx + nw + self.nu}), got {G.shape}")
        self.G = G

    @property
    def size(self) -> int:
        """Total size of Delta, sum of the r_i."""
        return sum(self.block_sizes.values())

    @property
    def block_names(self) -> tuple[str, ...]:
        """Names of the Delta blocks, in order."""
        return tuple(self.block_sizes)

    def partition(self) -> dict[str, np.ndarray]:
        """The nine blocks of G, keyed by row and column: 'x', 'w' (Delta channels), 'u'/'y'."""
        nx, nw = self.nx, self.size
        rows = {"x": slice(0, nx), "w": slice(nx, nx + nw), "y": slice(nx + nw, None)}
        cols = {"x": slice(0, nx), "w": slice(nx, nx + nw), "u": slice(nx + nw, None)}
        return {r + c: self.G[rs, cs] for r, rs in rows.items() for c, cs in cols.items()}

    def delta_diagonal(self, rho) -> np.ndarray:
        """Diagonal of Delta, shape ``(..., size)``, from rho (array in block order or a mapping)."""
        if isinstance(rho, Mapping):
            unknown = set(rho) - set(self.block_sizes)
            missing = set(self.block_sizes) - set(rho)
            if unknown or missing:
                raise ShapeError(f"rho names must match the blocks {list(self.block_sizes)}: "
                                 f"unknown {sorted(unknown)}, missing {sorted(missing)}")
            rho = np.stack([np.asarray(rho[name], dtype=float) for name in self.block_sizes], axis=-1)
        rho = np.asarray(rho, dtype=float)
        if rho.shape[-1:] != (len(self.block_sizes),):
            raise ShapeError(f"rho must have last dimension {len(self.block_sizes)}, got {rho.shape}")
        return np.repeat(rho, list(self.block_sizes.values()), axis=-1)

    def matrices(self, rho) -> np.ndarray:
        """The LPV matrix ``[A B; C D](rho)`` of shape ``(..., nx + ny, nx + nu)``.

        ``M(rho) = G_11 + G_12 Delta (I - G_22 Delta)^{-1} G_21`` where index 1 collects the
        state and performance channels and 2 the Delta channels.
        """
        nx, nw = self.nx, self.size
        keep_rows = np.r_[0:nx, nx + nw:self.G.shape[0]]
        keep_cols = np.r_[0:nx, nx + nw:self.G.shape[1]]
        g11 = self.G[np.ix_(keep_rows, keep_cols)]
        g12 = self.G[keep_rows, nx:nx + nw]
        g21 = self.G[nx:nx + nw, keep_cols]
        g22 = self.G[nx:nx + nw, nx:nx + nw]
        delta = self.delta_diagonal(rho)
        if nw == 0:
            return np.broadcast_to(g11, delta.shape[:-1] + g11.shape).copy()
        # varphi = (I - G22 Delta)^{-1} G21 [x; u]; vartheta = Delta varphi.
        lhs = np.eye(nw) - g22 * delta[..., None, :]
        try:
            phi = np.linalg.solve(lhs, np.broadcast_to(g21, delta.shape[:-1] + g21.shape))
        except np.linalg.LinAlgError as exc:
            raise ShapeError("the LFT is not well posed at this rho: I - G22 Delta is singular") from exc
        return g11 + g12 @ (delta[..., :, None] * phi)

    def __repr__(self) -> str:
        return f"LFT(nx={self.nx}, nu={self.nu}, ny={self.ny}, blocks={self.block_sizes}, dt={self.dt})"
