"""Benchmark of pipeline.iqc: assembly and solve time against LMI size, IPM, Clarabel and SCS side by side.

Columns: assembly, the solver's own time, the certificate checks (``check s``: every
whole-circle verification of the frequency route, :func:`pipeline.iqc.frequency.fdi_holds`, or
the eigenvalues of the KYP LMI), and the total. Each case is a random LFT (fixed seed,
:func:`pipeline.iqc.examples.random_lft`) with rate-bounded SLTV blocks (L = 2), a rectangular
norm-bounded Delta_E, disturbance inputs of which some are banded white (Omega = 2 pi / 3, poles
-0.9, 0.9), up to the case-study size (40 states, 45 parameter channels in 6 blocks, Delta_E
12 x 13, 13 disturbances, 12 outputs). Every solve runs in its own subprocess with a wall-clock
limit (the CPU is shared: one solve at a time).

Usage::

    python benchmarks/bench_iqc.py                       # cases up to "large": KYP with Clarabel
                                                         # and SCS, frequency route with IPM
    python benchmarks/bench_iqc.py --cases case --timeout 600
    python benchmarks/bench_iqc.py --methods kyp frequency --solvers CLARABEL SCS
    python benchmarks/bench_iqc.py --sizes --cases tiny small medium large case
    python benchmarks/bench_iqc.py --floor --cases large case   # the IPM's arithmetic floor
    python benchmarks/bench_iqc.py --solvers IPM --methods frequency --cases small medium \
        --coupled --unstacked --frozen     # coupled blocks; vertex LMIs stacked or not; lower bound
    python benchmarks/bench_iqc.py --solvers IPM --methods frequency --cases --model m6.pkl \
        --pole 0.9 --coupled --frozen  # a study model (see build_model), coupled, its lower bound
    git worktree add /tmp/old_tree <commit>             # then, old and new in the same sitting:
    python benchmarks/bench_iqc.py --solvers IPM --methods frequency --cases case --old /tmp/old_tree

With ``--old`` every solve runs twice, with this tree and with the old one (its own
``benchmarks/bench_iqc.py`` and its ``pipeline`` first on PYTHONPATH), and a line ``ratio`` gives
old / new of the total wall time and of the user CPU time of the solve's subprocess (the better
measure on a shared machine). Rows of the IPM also give its Newton iterations (``its``, over every
round) and the solve's seconds per iteration. ``--floor`` prints, per case, the operations of one
IPM iteration on the initial grid (:func:`iteration_flops`) and the seconds they
take at least at this machine's peak rate (a large ``dgemm``, one thread): the floor that no
tuning of the iteration's code can pass.

``--coupled`` adds the full-block multiplier of :mod:`pipeline.iqc.coupled` over every case's
SLTV blocks (``2^k`` vertex LMIs), with ``--unstacked`` each IPM row a second time with those LMIs
as separate blocks (not one family, :data:`pipeline.iqc.ipm.STACKED`) and their ratio;
``--frozen`` prints each case's frozen-parameter lower bound (:mod:`pipeline.iqc.frozen`) and
gamma over it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

CASES = {
    # name: (nx, parameter block sizes, Delta_E (rows, cols), n_disturbances, n_banded_white, ny)
    "tiny": (4, [2, 2], (2, 2), 2, 1, 2),
    "small": (8, [3, 3, 2], (3, 4), 4, 2, 3),
    "medium": (16, [4, 4, 4, 3], (5, 6), 6, 3, 5),
    "large": (24, [6, 6, 5, 5, 5], (8, 9), 9, 5, 8),
    "case": (40, [8, 8, 8, 7, 7, 7], (12, 13), 13, 7, 12),
}


def build(name: str):
    """The LFT, the descriptions and the signal IQCs of one case."""
    import numpy as np

    from pipeline.iqc import SLTV, BandedWhite, NormBounded
    from pipeline.iqc.examples import random_lft

    nx, sizes, (rows, cols), nd, nbw, ny = CASES[name]
    blocks = {f"rho{i}": r for i, r in enumerate(sizes)}
    blocks["E"] = max(rows, cols)
    lft = random_lft(nx, blocks, nd, ny, seed=2026)
    rng = np.random.default_rng(0)
    unc = {f"rho{i}": SLTV((-1.0, 1.0), rate=float(rng.uniform(0.05, 0.3)), basis_length=2, pole=-0.5)
           for i in range(len(sizes))}
    unc["E"] = NormBounded(0.3, shape=(rows, cols))
    signals = [BandedWhite(channels=list(range(nd - nbw, nd)), omega=2 * np.pi / 3, poles=(-0.9, 0.9))]
    return lft, unc, signals


def build_model(path: str, basis_length: int, pole: float):
    """The LFT, descriptions, signal IQCs and analysis settings of a study model saved at ``path``.

    The file is a pickle of a dict: ``closed`` (the closed-loop :class:`lftgym.LFT` the study's IQC
    stage analyses), ``bounds`` (``{block: {"range": (lo, hi), "rate": nu}}``, the SLTV data
    bounds), ``white_channels``, ``omega`` and ``poles`` (the banded-white signal IQC) and the
    study's ``grid``, ``eps`` and ``max_rounds``. Every block gets the rate-bounded SLTV multiplier
    with ``basis_length`` and ``pole``.
    """
    import pickle

    from pipeline.iqc import SLTV, BandedWhite

    with open(path, "rb") as f:
        model = pickle.load(f)
    unc = {n: SLTV(tuple(b["range"]), rate=b["rate"], basis_length=basis_length, pole=pole)
           for n, b in model["bounds"].items()}
    signals = [BandedWhite(channels=list(model["white_channels"]), omega=model["omega"],
                           poles=tuple(model["poles"]))]
    settings = {k: model[k] for k in ("grid", "eps", "max_rounds")}
    return model["closed"], unc, signals, settings


def _case(name: str, args):
    """``(lft, descriptions, signals, analysis settings)`` of a named case or of ``--model``."""
    if name == "model":
        return build_model(args.model, args.basis_length, args.pole)
    return (*build(name), {})


def _coupling(args):
    """``analyze``'s ``coupled`` keyword from ``--coupled`` (all blocks, or groups ``a,b/c,d``)."""
    if args.coupled is None:
        return False
    return True if args.coupled == "all" else [g.split(",") for g in args.coupled.split("/")]


def run_one(name: str, solver: str, method: str, args) -> dict:
    from pipeline.iqc import analyze

    if args.unstacked:      # the IPM looks for a tag no constraint carries: the vertex LMIs one by one
        from pipeline.iqc import ipm
        ipm.STACKED = "bench_iqc_unstacked"
    lft, unc, signals, settings = _case(name, args)
    t0 = time.perf_counter()
    res = analyze(lft, unc, solver=solver, signals=signals, method=method, coupled=_coupling(args),
                  **settings)
    return dict(gamma=res.gamma, verified=res.verified, status=res.status, dim=res.lmi_dim,
                nvar=res.n_variables, asm=res.assembly_time, solve=res.solve_time,
                verify=res.verify_time, total=time.perf_counter() - t0, nfreq=res.n_frequencies,
                solver_status=res.solver_status, iterations=res.ipm_iterations,
                multiplier=res.multiplier)


def sizes(name: str) -> str:
    """Sizes of the KYP SDP of one case, assembled but not solved."""
    from pipeline.iqc.assembly import assemble

    lft, unc, signals = build(name)
    t0 = time.perf_counter()
    aug, mults, terms, cons = assemble(lft, unc, signals=signals)
    t_asm = time.perf_counter() - t0
    n_mult = sum(v.size for m in mults for v in m.variables)
    n_p = aug.nX * (aug.nX + 1) // 2
    return (f"{name:7s} states {aug.nX:4d} (plant {aug.sig.nx}) inputs {aug.sig.nU:4d} LMI dim {aug.dim:4d} "
            f"multiplier vars {n_mult:6d} P vars {n_p:6d} numpy assembly {t_asm:.3f} s")


def iteration_flops(problem) -> dict[str, float]:
    """Real floating-point operations of one iteration of :func:`pipeline.iqc.ipm.solve_grid`, by kernel.

    Counted as the dense products the iteration takes (a complex multiply-add is 8 operations,
    a Hermitian eigen-decomposition ``16/3 n^3``, a Cholesky factor ``n^3 / 3``): the Schur
    complement's ``U`` and ``V`` and its products per pair of classes, the two ``A(dx)`` and two
    ``A*(R)`` (one each per direction), the eight ``n^3`` products of the directions
    (``S^-1 rp Z``, the corrector's ``S^-1 dS dZ``, ``S^-1 dS Z`` twice), the factors and inverses
    of ``S`` and ``Z`` (and the factors that accept their update), the four step lengths and the
    Cholesky factor of the Schur complement. Divided by the machine's rate it is a floor on the
    seconds of an iteration.
    """
    out = dict.fromkeys(["schur U V", "schur pairs", "apply adjoint", "directions", "factors",
                         "step lengths", "schur solve"], 0.0)
    for b in problem.blocks:
        K, n = b.base.shape[0], b.base.shape[1]
        nz = b.Yall.shape[1]
        out["schur U V"] += 2 * K * 8 * (nz * n * n + nz * nz * n)
        parts = [c for t in b.terms for c in t.classes]
        for a, ca in enumerate(parts):
            for cb in parts[:a + 1]:
                rows = 2 * K * len(ca.placements) * len(cb.placements)
                out["schur pairs"] += 2 * rows * (ca.size * cb.size) ** 2
        out["apply adjoint"] += 4 * K * 8 * (nz * n * n + sum(t.nz ** 2 * n for t in b.terms))
        out["directions"] += 8 * K * 8 * n ** 3
        out["factors"] += 2 * K * 8 * (n ** 3 / 3 + n ** 3 / 3 + n ** 3 / 3) + K * 8 * n ** 3
        out["step lengths"] += 4 * K * (2 * 8 * n ** 3 + 16 / 3 * n ** 3)
    out["schur solve"] = problem.n_var ** 3 / 3
    return out


def peak_rate() -> float:
    """Floating-point operations per second of a 2000 x 2000 ``dgemm`` (best of three)."""
    import numpy as np

    a = np.random.default_rng(0).random((2000, 2000))
    best = min(_timed(lambda: a @ a) for _ in range(3))
    return 2 * 2000 ** 3 / best


def _timed(f) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def floor(name: str, rate: float) -> str:
    """Operations of one IPM iteration of a case on its initial grid, and their seconds at ``rate``."""
    from pipeline.iqc import frequency as fd
    from pipeline.iqc import ipm
    from pipeline.iqc.assembly import assemble

    lft, unc, signals = build(name)
    aug, mults, terms, cons = assemble(lft, unc, signals=signals)
    omegas = fd.initial_grid(aug, 24)
    problem = ipm.GridTemplate(aug, terms, cons, 1e-6).problem(fd.responses(aug, omegas))
    flops = iteration_flops(problem)
    total = sum(flops.values())
    parts = ", ".join(f"{k} {v / 1e9:.2f}" for k, v in flops.items())
    return (f"{name:7s} {len(omegas)} frequencies, {problem.n_var} variables: {total / 1e9:.2f} GFLOP "
            f"per iteration ({parts}); at {rate / 1e9:.1f} GFLOP/s at least {total / rate:.3f} s")


def combinations(methods: list[str], solvers: list[str]) -> list[tuple[str, str]]:
    """(method, solver) pairs to run. IPM solves the frequency route only; when it is among the
    solvers, the frequency route runs with IPM alone (the cvxpy solvers are slower there than on KYP)."""
    solvers = [s.upper() for s in solvers]
    with_ipm = "IPM" in solvers
    return [(m, s) for m in methods for s in solvers
            if not with_ipm or (s == "IPM") == (m == "frequency")]


def _limit_memory(gb: float) -> None:
    limit = int(gb * 2 ** 30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=["tiny", "small", "medium", "large"], choices=list(CASES))
    ap.add_argument("--solvers", nargs="+", default=["IPM", "CLARABEL", "SCS"],
                    help="IPM (pipeline.iqc.ipm) runs the frequency route only; it is skipped for kyp")
    ap.add_argument("--methods", nargs="+", default=["kyp", "frequency"], choices=["kyp", "frequency"])
    ap.add_argument("--timeout", type=float, default=300.0, help="wall-clock limit per solve (s)")
    ap.add_argument("--max-memory-gb", type=float, default=6.0,
                    help="address-space limit of each solve's subprocess (the machine is shared)")
    ap.add_argument("--sizes", action="store_true", help="only print the SDP sizes of the cases")
    ap.add_argument("--floor", action="store_true",
                    help="only print the operations of one IPM iteration and their least time")
    ap.add_argument("--old", metavar="TREE", help="also run every solve with the checkout at TREE "
                    "(e.g. a git worktree of an earlier commit) and print old / new")
    ap.add_argument("--coupled", nargs="?", const="all", metavar="GROUPS",
                    help="add the coupled full-block multiplier (analyze(coupled=...)): over all SLTV "
                    "blocks, or over groups given as a,b/c,d")
    ap.add_argument("--model", metavar="FILE", help="add the case 'model': a study model saved as "
                    "build_model describes")
    ap.add_argument("--basis-length", type=int, default=2, help="--model: SLTV basis length L")
    ap.add_argument("--pole", type=float, default=-0.5, help="--model: SLTV basis pole")
    ap.add_argument("--unstacked", action="store_true",
                    help="with --coupled: each IPM solve again with the vertex LMIs unstacked")
    ap.add_argument("--frozen", action="store_true", help="print each case's frozen lower bound")
    ap.add_argument("--one", nargs=3, metavar=("CASE", "SOLVER", "METHOD"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sizes:
        for name in args.cases:
            print(sizes(name))
        return
    if args.floor:
        rate = peak_rate()
        for name in args.cases:
            print(floor(name, rate))
        return
    if args.one:
        print(json.dumps(run_one(*args.one, args)))
        return
    if args.model:
        args.cases = [*args.cases, "model"]
    head = (f"{'case':7s} {'method':9s} {'solver':8s} {'dim':>4s} {'nvar':>6s} {'asm s':>7s} "
            f"{'solve s':>8s} {'check s':>8s} {'total s':>8s} {'gamma':>10s}  status")
    print(head)
    print("-" * len(head))
    for name in args.cases:
        if args.frozen:
            bound = frozen_row(name, args)
        for method, solver in combinations(args.methods, args.solvers):
            new = _run(name, method, solver, args, None)
            if args.frozen and new and new[2]:
                print(f"{'frozen':7s} {method:9s} {solver:8s} lower bound {bound:.6f}, gamma / bound "
                      f"{new[2] / bound:.4f}", flush=True)
            if args.unstacked and args.coupled and solver == "IPM":
                flat = _run(name, method, solver, args, None, unstacked=True)
                if new and flat:
                    print(f"{'ratio':7s} {method:9s} {solver:8s} unstacked / stacked: total "
                          f"{flat[0] / new[0]:.2f}x, user CPU {flat[1] / new[1]:.2f}x", flush=True)
            if args.old:
                old = _run(name, method, solver, args, args.old)
                if new and old:
                    print(f"{'ratio':7s} {method:9s} {solver:8s} old / new: total {old[0] / new[0]:.2f}x, "
                          f"user CPU {old[1] / new[1]:.2f}x ({old[1]:.1f} s against {new[1]:.1f} s)",
                          flush=True)


def frozen_row(name: str, args) -> float:
    """The frozen-parameter lower bound of a case (its row printed)."""
    from pipeline.iqc.frozen import frozen_bound

    lft, unc, signals, _ = _case(name, args)
    fb = frozen_bound(lft, unc, signals=signals)
    print(f"{name:7s} frozen lower bound {fb.gamma:.6f} ({fb.found_by}, {fb.n_evaluated} frozen systems, "
          f"{fb.seconds:.1f} s)", flush=True)
    return fb.gamma


def _run(name: str, method: str, solver: str, args, tree: str | None,
         unstacked: bool = False) -> tuple[float, float, float | None] | None:
    """One solve in a subprocess, its table row printed; (total wall s, user CPU s, gamma), or None if it failed.

    ``tree``: the root of another checkout to run instead of this one (``--old``).
    """
    script, env, label = __file__, dict(os.environ), solver + ("+cpl" if args.coupled else "")
    options = ["--basis-length", str(args.basis_length), "--pole", repr(args.pole)]
    options += ["--model", args.model] if args.model else []
    options += ["--coupled", args.coupled] if args.coupled else []
    if unstacked:
        options.append("--unstacked")
        label += " flat"
    if tree:
        script = os.path.join(tree, "benchmarks", "bench_iqc.py")
        env["PYTHONPATH"] = os.pathsep.join([tree, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        label = "old " + solver
    cmd = [sys.executable, script, "--one", name, solver, method, *options]
    t0, cpu0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=env,
                             preexec_fn=lambda: _limit_memory(args.max_memory_gb))
        r = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else None
        err = "" if r else (f"crashed: signal {-out.returncode} (memory limit "
                            f"{args.max_memory_gb:g} GB?)" if out.returncode < 0 else
                            (out.stderr.strip().splitlines() or ["?"])[-1][:70])
    except subprocess.TimeoutExpired:
        r, err = None, f"not finished within {args.timeout:.0f} s"
    cpu = resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime - cpu0
    if r is None:
        print(f"{name:7s} {method:9s} {label:8s} {'':>4s} {'':>6s} {'':>7s} {'':>8s} {'':>8s} "
              f"{time.perf_counter() - t0:8.1f} {'-':>10s}  {err}", flush=True)
        return None
    gamma = f"{r['gamma']:.6f}" if r["gamma"] is not None else "None"
    its = r.get("iterations") or 0  # an older tree's rows may not have it
    per = f", {its} its, {r['solve'] / its:.3f} s/it" if its else ""
    print(f"{name:7s} {method:9s} {label:8s} {r['dim']:4d} {r['nvar']:6d} {r['asm']:7.2f} "
          f"{r['solve']:8.2f} {r['verify']:8.2f} {r['total']:8.2f} {gamma:>10s}  {r['status']} "
          f"({r['solver_status']}{', %d freqs' % r['nfreq'] if r['nfreq'] else ''}{per}"
          f"{', ' + r['multiplier'] if r.get('multiplier') else ''}, user CPU {cpu:.1f} s)", flush=True)
    return r["total"], cpu, r["gamma"]


if __name__ == "__main__":
    main()
