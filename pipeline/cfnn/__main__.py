"""``python -m pipeline.cfnn``: the parameter-reduction study on the UAS EOM (Table I of the paper)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from lftgym._checks import MAX_SEED
from lftgym._cli import heartbeat, run_command, writable_file


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The arguments, range-checked (argparse's one-line error on a bad one)."""
    parser = argparse.ArgumentParser(prog="python -m pipeline.cfnn", description=__doc__)
    parser.add_argument("--quick", action="store_true",
                        help="small version (8 flights of 30 s, those that leave the envelope dropped; "
                             "5 epochs): about a minute")
    parser.add_argument("--out", type=Path, help="write the rows (and the set-up) to this JSON file")
    parser.add_argument("--flights", type=int, help="closed-loop flights (default 72, quick 8)")
    parser.add_argument("--duration", type=float, default=30.0, help="flight length in s (default 30)")
    parser.add_argument("--epochs", type=int, help="max epochs per m (default 30, quick 5)")
    parser.add_argument("--patience", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--sigma-bar", type=float, default=1e-6)
    parser.add_argument("--m", type=int, nargs="+", help="reduced sizes (default l-1 .. 1; l = 6 on the UAS EOM)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for option, value, ok in (("--flights", args.flights, args.flights is None or args.flights >= 1),
                              ("--duration", args.duration, math.isfinite(args.duration) and args.duration > 0),
                              ("--epochs", args.epochs, args.epochs is None or args.epochs >= 1),
                              ("--patience", args.patience, args.patience >= 1),
                              ("--lr", args.lr, math.isfinite(args.lr) and args.lr > 0),
                              ("--sigma-bar", args.sigma_bar, math.isfinite(args.sigma_bar) and args.sigma_bar >= 0),
                              ("--m", args.m, all(m >= 1 for m in args.m or ())),
                              ("--seed", args.seed, 0 <= args.seed <= MAX_SEED)):
        if not ok:
            parser.error(f"{option} {value} is out of range (flights, epochs, patience and m at least 1, "
                         "duration and lr positive and finite, sigma-bar finite and not negative, seed "
                         "in 0 .. 2**63 - 1)")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the study, print the table and optionally write it as JSON; returns the exit status.

    ``--out`` is checked, and ``--m`` against l, before the flights and the training.
    """
    args = parse_args(argv)
    return run_command(lambda: _study(args), interrupted="nothing was saved (the m done so far are "
                       "printed above; --out is written at the end)")


def _study(args: argparse.Namespace) -> int:
    if args.out is not None:
        writable_file(args.out)
    import torch

    from pipeline.cfnn.study import format_table, rows_as_dicts, run_study, uas_case
    flights = args.flights or (8 if args.quick else 72)
    duration = args.duration
    epochs = args.epochs or (5 if args.quick else 30)
    torch.set_num_threads(1)
    with heartbeat("set-up", every=10.0):
        case = uas_case(n_flights=flights, duration=duration, seed=args.seed, ms=args.m, log=_say)
    options = dict(max_epochs=epochs, patience=args.patience, lr=args.lr, sigma_bar=args.sigma_bar,
                   seed=args.seed)
    rows = run_study(case, ms=args.m, log=_say, **options)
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
