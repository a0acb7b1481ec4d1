"""The cascade feedforward network of the paper's Fig. 1: fixed first layer, encoder, linear decoder."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from lftgym.errors import ConfigError, ShapeError


class CascadeNet(nn.Module):
    """The CFNN of Fig. 1, eqs. (10)-(12), with a linear path beside the encoder's tanh layers.

    ``rho = W1 w`` (eq. (10), fixed), ``c1 = (rho - shift) / scale`` (a fixed standardisation,
    part of the encoder eta), then ``n_encoder - 1`` layers ``c_k = tanh(W_k c_{k-1} + b_k)``
    (eq. (11)), the last of width ``m``, and the linear decoder ``rho_hat = W mu + b`` (eq. (12)).
    The output is ``[w; rho_hat]``, the input concatenated with the decoder's output (the cascade
    connection).

    With ``linear_path`` (the default) the encoder is ``mu = L c1 + c_{n_e}``: a linear map of
    the standardised rho added to the tanh layers' output, a cascade connection from the
    encoder's input to its output. It lets the network hold a linear reduction exactly (the PCA
    projection, ``CFNN(init="pca")``, with the last tanh layer at zero) and leaves the tanh layers
    the nonlinear part; without it, eq. (11) as it stands.

    Exact at trim (``trim_exact``, the default): the encoder is eq. (11) less its value at the
    operating point, ``mu = eta(rho) - eta(0)``, and the decoder (12) has no bias, ``b = 0``. So
    the operating point (``w = 0``, ``rho = 0``) maps to ``mu = 0`` and back to ``rho_hat = 0``
    exactly (``x - x = 0`` in floating point), and the reduced system ``M_hat(mu) = M(rho_hat)``
    of eq. (9) equals ``M(0)``, the linearisation ``[A_d B_d; C_d D_d]`` (eq. (4)), at trim by
    construction. The maps are those of eqs. (11)-(12) with ``b = -W eta(0)``: the decoder
    constrained to ``rho_hat(mu(0)) = 0``, and mu shifted so that trim is the nominal point of the
    reduced LFT (mu = 0).

    Parameters
    ----------
    W1 : array, shape (l, n + nu)
        The known weight of the first layer (the scheduling selection).
    m : int
        Number of reduced parameters, ``1 <= m < l``.
    n_encoder : int
        Number of encoder layers ``n_e`` counting the fixed one (the paper uses 2).
    hidden : int
        Width of the encoder layers between the fixed layer and ``mu`` (used when ``n_e > 2``).
    shift, scale : array, shape (l,)
        Fixed standardisation of rho (zero and one when omitted).
    trim_exact : bool
        Encoder shifted by its value at trim and decoder without bias (see above); False: eqs.
        (11)-(12) as they stand.
    linear_path : bool
        Add the linear map ``L c1`` to the encoder's output (see above).
    dtype : torch.dtype
        Floating type of all weights.
    """

    def __init__(self, W1, m: int, *, n_encoder: int = 2, hidden: int = 32, shift=None, scale=None,
                 trim_exact: bool = True, linear_path: bool = True, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        W1 = np.asarray(W1, dtype=float)
        if W1.ndim != 2:
            raise ShapeError(f"W1 must be a matrix (l, n + nu), got shape {W1.shape}")
        l = W1.shape[0]
        if not 1 <= int(m) < l:
            raise ConfigError(f"m must satisfy 1 <= m < l = {l} (fewer reduced parameters than "
                              f"scheduling parameters), got m = {m}")
        if int(n_encoder) < 2:
            raise ConfigError(f"n_encoder counts the fixed layer and must be >= 2, got {n_encoder}")
        if int(hidden) < 1:
            raise ConfigError(f"hidden must be a positive width, got {hidden}")
        self.n_params, self.m = l, int(m)
        self.register_buffer("W1", torch.as_tensor(W1, dtype=dtype))
        shift = np.zeros(l) if shift is None else np.asarray(shift, dtype=float)
        scale = np.ones(l) if scale is None else np.asarray(scale, dtype=float)
        if shift.shape != (l,) or scale.shape != (l,) or np.any(scale <= 0):
            raise ShapeError(f"shift and scale must have shape ({l},), scale positive")
        self.register_buffer("shift", torch.as_tensor(shift, dtype=dtype))
        self.register_buffer("scale", torch.as_tensor(scale, dtype=dtype))
        self.trim_exact = bool(trim_exact)
        widths = [l] + [int(hidden)] * (int(n_encoder) - 2) + [self.m]
        self.encoder = nn.ModuleList(nn.Linear(a, b, dtype=dtype) for a, b in zip(widths, widths[1:]))
        self.linear = nn.Linear(l, self.m, bias=False, dtype=dtype) if linear_path else None
        self.decoder = nn.Linear(self.m, l, bias=not self.trim_exact, dtype=dtype)

    def rho(self, w: torch.Tensor) -> torch.Tensor:
        """First layer, eq. (10): ``rho = W1 w``."""
        return w @ self.W1.T

    def standardize(self, rho: torch.Tensor) -> torch.Tensor:
        """The fixed standardisation ``(rho - shift) / scale`` that starts the encoder."""
        return (rho - self.shift) / self.scale

    def encode_rho(self, rho: torch.Tensor) -> torch.Tensor:
        """``mu = eta(rho)``, eq. (11)."""
        return self.encode_standardized(self.standardize(rho))

    def encode_standardized(self, c: torch.Tensor) -> torch.Tensor:
        """The trainable encoder layers, eq. (11), and the linear path from standardised rho (less
        their value at trim when ``trim_exact``)."""
        if self.trim_exact:
            c = torch.cat([c, self.standardize(torch.zeros_like(c[:1]))], dim=0)
        h = c
        for layer in self.encoder:
            h = torch.tanh(layer(h))
        if self.linear is not None:
            h = h + self.linear(c)
        return h[:-1] - h[-1:] if self.trim_exact else h

    def decode(self, mu: torch.Tensor) -> torch.Tensor:
        """``rho_hat = W mu + b``, eq. (12)."""
        return self.decoder(mu)

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        """The network's output ``[w; rho_hat]`` for a batch ``w`` of shape (N, n + nu)."""
        return torch.cat([w, self.decode(self.encode_rho(self.rho(w)))], dim=-1)

    def weights(self) -> list[nn.Parameter]:
        """The trainable weight matrices (the regularised parameters of eq. (13)), the linear path's too."""
        extra = [] if self.linear is None else [self.linear]
        return [layer.weight for layer in [*self.encoder, *extra, self.decoder]]

    def biases(self) -> list[nn.Parameter]:
        """The trainable biases (not regularised; the decoder has none when ``trim_exact``)."""
        return [layer.bias for layer in [*self.encoder, self.decoder] if layer.bias is not None]

    def weight_norm2(self) -> torch.Tensor:
        """Sum of the squared Frobenius norms of the trainable weights (biases excluded), eq. (13)."""
        return sum((w ** 2).sum() for w in self.weights())

    def decoder_bias(self) -> np.ndarray:
        """The decoder bias ``b`` of eq. (12) as a numpy array (zeros when ``trim_exact``)."""
        bias = self.decoder.bias
        return np.zeros(self.n_params) if bias is None else bias.detach().numpy().copy()

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Encoder weights and biases as numpy arrays, in order."""
        return [(layer.weight.detach().numpy().copy(), layer.bias.detach().numpy().copy())
                for layer in self.encoder]

    def numpy_linear(self) -> np.ndarray | None:
        """The linear path's matrix ``L`` (m, l) as a numpy array (None without one)."""
        return None if self.linear is None else self.linear.weight.detach().numpy().copy()
