"""Benchmark: CFNN training time per m on 100,000 samples of the UAS case (target < 60 s per m).

Run: ``python benchmarks/bench_cfnn.py [--samples 100000] [--epochs 30] [--m 5 4 3 2 1]``.
Prints, per m, the epochs run, the training time (wall clock and this process's CPU time), the
time per epoch and per minibatch step, and the losses; the machine's load average is printed
beside the figures, since the 2 cores are shared.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from pipeline.cfnn import CFNN, PCAReduction
from pipeline.cfnn.study import uas_case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--patience", type=int, default=8)
    parser.add_argument("--m", type=int, nargs="+", default=[5, 4, 3, 2, 1])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    # 30 s flights of 1500 samples, as in the study; some leave the envelope and are dropped.
    flights = int(np.ceil(args.samples / 1500 / 0.8)) + 2
    case = uas_case(n_flights=flights, duration=30.0)
    z = case.trajectories.reshape(-1, case.trajectories.shape[-1])
    if z.shape[0] < args.samples:
        raise SystemExit(f"only {z.shape[0]} samples from {flights} flights; lower --samples")
    z = z[:args.samples]
    print(f"data: {z.shape[0]} samples of z_bar (UAS closed loop), l = {case.lpv.n_params}, "
          f"set-up {time.perf_counter() - start:.1f} s; torch threads {args.threads}; "
          f"max_epochs {args.epochs}, patience {args.patience}, minibatch 128")
    print(f"{'m':>3} {'epochs':>6} {'train s':>8} {'cpu s':>7} {'s/epoch':>8} {'ms/step':>8} "
          f"{'V_L':>11} {'PCA V_L':>11} {'load avg':>8}")
    for m in args.m:
        cpu = time.process_time()
        fit = CFNN(m=m, max_epochs=args.epochs, patience=args.patience, n_threads=args.threads,
                   seed=0).fit(case.lpv, case.W1, z)
        cpu = time.process_time() - cpu
        pca = PCAReduction(m=m).fit(case.lpv, case.W1, z)
        epochs = len(fit.history_) - 1
        steps = epochs * (int(round(0.8 * z.shape[0])) // 128)
        print(f"{m:>3} {epochs:>6} {fit.seconds_:>8.1f} {cpu:>7.1f} {fit.seconds_ / epochs:>8.2f} "
              f"{1e3 * fit.seconds_ / steps:>8.2f} {fit.val_loss_:>11.4e} {pca.val_loss_:>11.4e} "
              f"{os.getloadavg()[0]:>8.2f}", flush=True)


if __name__ == "__main__":
    main()
