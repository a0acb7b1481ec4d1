"""Random discrete LFTs with a known robust stability margin, for tests and benchmarks."""

from __future__ import annotations

import numpy as np

from lftgym.lft import LFT


def random_lft(nx: int, blocks: dict[str, int], nu: int, ny: int, *, seed: int,
               contraction: float = 0.9, io_scale: float = 1.0) -> LFT:
    """A random LFT whose ``[[G_xx, G_xw], [G_wx, G_ww]]`` has spectral norm ``contraction``.

    With every block bounded by 1 in norm (``|rho_i| <= 1``, ``||Delta_E|| <= 1``) the closed loop
    is then quadratically stable with ``V = |x|^2`` (a small-gain argument), so the IQC problem
    with those bounds is feasible. The other blocks are Gaussian, scaled by ``io_scale``.
    """
    rng = np.random.default_rng(seed)
    nw = sum(blocks.values())
    core = rng.standard_normal((nx + nw, nx + nw))
    core *= contraction / np.linalg.norm(core, 2)
    G = io_scale * rng.standard_normal((nx + nw + ny, nx + nw + nu)) / np.sqrt(nx + nw + nu)
    G[:nx + nw, :nx + nw] = core
    return LFT(G, nx, blocks, nu, ny, dt=1.0)
