"""Scheduling-parameter reduction with the cascade feedforward network (the paper's Section IV).

``CFNN`` trains ``mu = eta(rho)`` and a linear decoder ``rho_hat = W mu + b`` on eq. (13);
``PCAReduction`` is the linear baseline; ``expand_lpv`` writes ``M(W mu + b)`` exactly as a
``PolyLPV`` in mu; ``ReducedSystem`` bundles it with its LFT, the bounds of mu and the encoder.
"""

from __future__ import annotations

from pipeline.cfnn.data import ReductionData, prepare_data
from pipeline.cfnn.network import CascadeNet
from pipeline.cfnn.pca import PCAReduction
from pipeline.cfnn.reduced import Encoder, ReducedSystem, build_reduced, expand_lpv, trajectory_bounds
from pipeline.cfnn.torch_lpv import TorchPolyLPV
from pipeline.cfnn.training import CFNN

__all__ = ["CFNN", "CascadeNet", "Encoder", "PCAReduction", "ReducedSystem", "ReductionData",
           "TorchPolyLPV", "build_reduced", "expand_lpv", "prepare_data", "trajectory_bounds"]
