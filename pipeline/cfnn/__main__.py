"""``python -m pipeline.cfnn``: the parameter-reduction study on the UAS EOM (Table I of the paper)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from pipeline.cfnn.study import format_table, rows_as_dicts, run_study, uas_case


def main(argv: list[str] | None = None) -> int:
    """Run the study, print the table and optionally write it as JSON."""
    parser = argparse.ArgumentParser(prog="python -m pipeline.cfnn", description=__doc__)
    parser.add_argument("--quick", action="store_true",
                        help="small version (8 flights of 30 s, 5 epochs): about a minute")
    parser.add_argument("--out", type=Path, help="write the rows (and the set-up) to this JSON file")
    parser.add_argument("--flights", type=int, help="closed-loop flights (default 72, quick 8)")
    parser.add_argument("--duration", type=float, default=30.0, help="flight length in s (default 30)")
    parser.add_argument("--epochs", type=int, help="max epochs per m (default 30, quick 5)")
    parser.add_argument("--patience", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--sigma-bar", type=float, default=1e-6)
    parser.add_argument("--m", type=int, nargs="+", help="reduced sizes (default l-1 .. 1)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    flights = args.flights or (8 if args.quick else 72)
    duration = args.duration
    epochs = args.epochs or (5 if args.quick else 30)
    torch.set_num_threads(1)
    case = uas_case(n_flights=flights, duration=duration, seed=args.seed)
    options = dict(max_epochs=epochs, patience=args.patience, lr=args.lr, sigma_bar=args.sigma_bar,
                   seed=args.seed)
    rows = run_study(case, ms=args.m, log=lambda line: print(line, file=sys.stderr, flush=True), **options)
    print(format_table(case, rows))
    if args.out is not None:
        payload = {"system": case.name, "params": list(case.lpv.param_names),
                   "full_delta_size": case.full_delta_size,
                   "samples": int(case.trajectories.shape[0] * case.trajectories.shape[1]),
                   "flights": flights, "kept_flights": int(case.trajectories.shape[0]),
                   "duration": duration, "settings": options, "rows": rows_as_dicts(rows)}
        args.out.write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
