"""The study's plots: CFNN losses, the falsification curves, the Delta_E bounds, gamma against the
frozen and the sandwich's lower bounds, gamma against the size of the certified box (with
``iqc.box_scales``), and the coverage of the envelope (PNG files beside ``report.md``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.study.results import PAIR_TEXT, PAIRS, iqc_entry, pairs_of, settings_of, sig4
from pipeline.study.trade_off import SETTING_TEXT


def _m_label(res: dict) -> str:
    """The axis label of m, with this run's l."""
    return f"m (0: linearised model, l = {len(res['lpv']['params'])}: full LPV model)"


def _integer_m(ax, ms, res: dict) -> None:
    ax.set_xticks(list(ms))
    ax.set_xlabel(_m_label(res))


def _log_if_wide(ax, values, axis: str = "y", span: float = 20.0) -> None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x) and x > 0], float)
    if v.size and v.max() / v.min() > span:
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")


def write_plots(res: dict, out: Path) -> list[str]:
    """Write the PNG plots of a run's results into ``out``; returns their file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made = []

    def save(fig, name: str, *, dpi: int = 110) -> None:
        fig.savefig(out / name, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        made.append(name)

    if res["cfnn"]:
        fig = plot_cfnn(plt, res)
        save(fig, "cfnn_loss.png")
    if res["error_gain"]:
        save(plot_falsification(plt, res), "falsification.png")
        save(plot_error_bounds(plt, res), "delta_e.png")
        save(plot_gamma(plt, res), "gamma.png")
    if res.get("box_curve"):
        save(plot_box_curve(plt, res), "box_curve.png")
    unit = np.asarray(res["coverage"]["unit_samples"])
    if unit.size:
        save(plot_coverage(plt, res, unit), "coverage.png", dpi=90)
    return made


def _legend_outside(ax_or_fig, **kwargs) -> None:
    """A legend to the right of the axes (or figure), where it hides no curve."""
    ax_or_fig.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def plot_cfnn(plt, res: dict):
    rows = sorted(res["cfnn"], key=lambda r: r["m"])
    m = [r["m"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for key, label, style, colour in (("train_loss", "CFNN T_L", "o-", "C0"), ("val_loss", "CFNN V_L", "s-", "C1"),
                                      ("pca_train_loss", "PCA T_L (the CFNN's start)", "o--", "C0"),
                                      ("pca_val_loss", "PCA V_L (the CFNN's start)", "s--", "C1"),
                                      ("affine_pca_val_loss", "affine PCA V_L (not exact at trim)", "^:", "0.4")):
        ys = [r.get(key) for r in rows]
        if all(y is None for y in ys):
            continue
        ax.semilogy(m, [np.nan if y is None else y for y in ys], style, color=colour,
                    mfc="none" if "pca" in key else colour, label=label)
    ax.set_xticks(m)
    ax.set(xlabel="m (reduced parameters)", ylabel="loss (data term of eq. 13)",
           title=f"CFNN and PCA loss against m (l = {len(res['lpv']['params'])})")
    if len(m) == 1:
        ax.set_xlim(m[0] - 1, m[0] + 1)
    ax.grid(True, which="both", alpha=0.3)
    _legend_outside(ax)
    return fig


def plot_falsification(plt, res: dict):
    """Best ratio so far against simulations: per error pair, the falsifier (solid) and Monte Carlo
    (dashed) for each m, on a log scale where they differ by orders of magnitude; the sandwich's
    search beside them, without an axis offset."""
    from matplotlib.lines import Line2D
    errors = res["error_gain"]
    s = res["sandwich"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    agent = None
    for ax, pair in zip(axes, PAIRS):
        if pair not in pairs_of(errors):
            ax.set_axis_off()
            continue
        values = []
        for i, (m, entry) in enumerate(sorted(errors.items())):
            e = entry[pair]
            agent = e["agent"]
            for key, style in (("agent_curve", "-"), ("mc_curve", "--")):
                curve = np.asarray(e.get(key) or [], float)
                if curve.size:
                    ax.plot(np.arange(1, curve.size + 1), np.where(curve > 0, curve, np.nan), style, color=f"C{i}")
                    values += list(curve)
        _log_if_wide(ax, values)
        ax.set(xlabel="simulations", ylabel="best ||delta y|| / ||d|| so far",
               title=f"Delta_E, {pair} pair: {PAIR_TEXT[pair]}")
        ax.grid(True, which="both", alpha=0.3)
    ax = axes[2]
    curve = np.asarray(s["curve"], float)
    ax.plot(np.arange(1, curve.size + 1), curve, "-k")
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    if curve.size and curve.max() > 0 and np.ptp(curve) < 0.05 * curve.max():
        ax.set_ylim(0.95 * curve.max(), 1.05 * curve.max())        # a small change drawn small
    if curve.size and curve[0] > 0:
        ax.text(0.98, 0.04, f"first {sig4(curve[0])}, best {sig4(curve.max())} "
                f"(+{sig4(100 * (curve.max() / curve[0] - 1))} %)", transform=ax.transAxes, ha="right",
                va="bottom", fontsize=8)
    ax.set(xlabel="simulations", ylabel="best ||output|| / ||d|| so far",
           title=f"nonlinear loop's gain ({s['agent']}; sandwich: lower bound)")
    ax.grid(True, alpha=0.3)
    handles = [Line2D([], [], color=f"C{i}", label=f"m = {m}") for i, m in enumerate(sorted(errors))]
    handles += [Line2D([], [], color="k", ls="-", label=f"{agent or 'falsifier'} (the falsifier)"),
                Line2D([], [], color="k", ls="--", label="Monte Carlo (same budget)")]
    fig.tight_layout()
    fig.legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 0.93))
    return fig


def plot_error_bounds(plt, res: dict):
    errors = res["error_gain"]
    ms = sorted(errors)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    values = []
    for pair, colour in zip(PAIRS, ("C0", "C1")):
        if pair not in pairs_of(errors):
            continue
        for key, style, who in (("agent_bound", "o-", "falsification"), ("mc_bound", "s--", "Monte Carlo")):
            ys = [errors[m][pair].get(key) for m in ms]
            if all(y is None for y in ys):
                continue
            values += ys
            ax.plot(ms, [np.nan if y is None else y for y in ys], style, color=colour, mfc="none" if key ==
                    "mc_bound" else colour, label=f"{pair} pair, {who}")
    _integer_m(ax, ms, res)
    if len(ms) == 1:
        ax.set_xlim(ms[0] - 1, ms[0] + 1)
    _log_if_wide(ax, values)
    ax.set(ylabel="Delta_E bound (max ||delta y|| / ||d||)", title="Delta_E bound against m (Table II)")
    ax.grid(True, which="both", alpha=0.3)
    _legend_outside(ax)
    return fig


def plot_gamma(plt, res: dict):
    """Bars per chosen m: gamma without Delta_E and with each pair's bound; a tick over each m: its
    frozen lower bound; a line: the sandwich's lower bound."""
    ms = sorted(res["error_gain"])
    gain = res["sandwich"]["gain"]
    colours = {"nominal": "C0", "eom": "C2", "iqc": "C3"}
    series = [(f"gamma, Delta_E: {SETTING_TEXT[label]}", [iqc_entry(res, m, label) for m in ms], colours[label])
              for label in ["nominal", *settings_of(res)]]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.5 * len(ms) + 4), 4))
    width = 0.8 / len(series)
    x = np.arange(len(ms))
    heights = [gain]
    for j, (label, entries, colour) in enumerate(series):
        ys = np.array([e["gamma"] if e["verified"] and e["gamma"] is not None else np.nan for e in entries])
        heights += list(ys[np.isfinite(ys)])
        pos = x + (j - 0.5 * (len(series) - 1)) * width
        ax.bar(pos, np.nan_to_num(ys), width, color=colour, label=label)
        for p, y, e in zip(pos, ys, entries):
            if np.isfinite(y):
                ax.annotate(sig4(y), (p, y), xytext=(0, 2), textcoords="offset points", ha="center",
                            va="bottom", fontsize=7)
            else:           # no bar: its status at the bottom of the axes (also on a log axis)
                ax.annotate(e["status"], (p, 0.02), xycoords=("data", "axes fraction"), ha="center",
                            va="bottom", fontsize=7, rotation=90, color=colour,
                            bbox={"fc": "white", "ec": "none", "pad": 1})
    lower = np.array([iqc_entry(res, m, "nominal").get("lower_bound") or np.nan for m in ms], float)
    shown = np.isfinite(lower)
    if shown.any():
        heights += list(lower[shown])
        ax.hlines(lower[shown], x[shown] - 0.45, x[shown] + 0.45, color="k", lw=2.0,
                  label="frozen lower bound of every gamma of m")
    ax.axhline(gain, color="k", ls="--", lw=1.2, label=f"falsified lower bound {sig4(gain)} (sandwich)")
    ax.set_xticks(x, [str(m) for m in ms])
    ax.set_xlim(-0.7, len(ms) - 0.3)
    ax.set_xlabel(_m_label(res))
    positive = [h for h in heights if h > 0]
    if positive and max(positive) / min(positive) > 20:
        ax.set_yscale("log")
        ax.set_ylim(min(positive) / 3, max(positive) * 3)
    else:
        ax.set_ylim(0, 1.15 * max(heights))
    ax.set(ylabel=f"l2 gain from d to {'x_bar' if res['system'] == 'uas' else 'y'}",
           title="IQC gamma (upper bounds) and the lower bounds")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    _legend_outside(ax)
    return fig


def plot_box_curve(plt, res: dict):
    """Per m: verified gamma without Delta_E (solid) and its frozen lower bound (dashed) against the
    scale of the SLTV box about its centre."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    values = []
    for k, (m, rows) in enumerate(sorted(res["box_curve"].items(), key=lambda kv: int(kv[0]))):
        rows = sorted(rows, key=lambda e: e["box_scale"])
        scale = [e["box_scale"] for e in rows]
        gamma = [e["gamma"] if e["verified"] and e["gamma"] is not None else np.nan for e in rows]
        lower = [e["lower_bound"] if e.get("lower_bound") is not None else np.nan for e in rows]
        values += [v for v in gamma + lower if np.isfinite(v)]
        ax.plot(scale, gamma, "o-", color=f"C{k}", label=f"m = {m}: verified gamma")
        ax.plot(scale, lower, "s--", color=f"C{k}", mfc="none", label=f"m = {m}: frozen lower bound")
    _log_if_wide(ax, values)
    ax.set(xlabel="scale of the SLTV box about its centre (1: the data's ranges)",
           ylabel=f"l2 gain from d to {'x_bar' if res['system'] == 'uas' else 'y'}",
           title="gamma without Delta_E against the size of the certified box")
    ax.grid(True, which="both", alpha=0.3)
    _legend_outside(ax)
    return fig


def plot_coverage(plt, res: dict, unit: np.ndarray):
    from matplotlib.colors import LogNorm
    names = res["coverage"]["variables"]
    # The scheduling parameters first (the coverage that matters for the LPV model).
    first = [names.index(p) for p in res["lpv"]["params"] if p in names]
    cols = first + [i for i in range(len(names)) if i not in first]
    unit, names = unit[:, cols], [names[i] for i in cols]
    k = min(unit.shape[1], 6)
    bins = 15
    counts = {(i, j): np.histogram2d(unit[:, j], unit[:, i], bins=bins, range=[[0, 1], [0, 1]])[0]
              for i in range(k) for j in range(k) if i != j}
    norm = LogNorm(1, max(2.0, max((c.max() for c in counts.values()), default=2.0)))
    fig, axes = plt.subplots(k, k, figsize=(1.9 * k + 1.5, 1.9 * k), squeeze=False)
    fig.subplots_adjust(top=0.93, wspace=0.2, hspace=0.12)
    image = None
    for i in range(k):
        for j in range(k):
            ax = axes[i][j]
            if i == j:
                ax.hist(unit[:, i], bins=20, range=(0, 1), color="C0")
                ax.set_yticks([])
            else:
                empty = np.ma.masked_equal(counts[(i, j)].T, 0)     # empty cells white
                image = ax.imshow(empty, origin="lower", extent=(0, 1, 0, 1), aspect="auto",
                                  cmap="viridis", norm=norm)
                ax.set_yticks([0, 0.5, 1], ["0", "0.5", "1"])
            ax.set_xticks([0, 0.5, 1], ["0", "0.5", "1"])
            ax.tick_params(labelsize=7)
            if i < k - 1:
                ax.set_xticklabels([])
            else:
                ax.set_xlabel(names[j], fontsize=8)
            if j > 0 or i == j:
                ax.set_yticklabels([])
            if j == 0:
                ax.set_ylabel(names[i] if i else f"{names[i]}\n(histogram)", fontsize=8)
    if image is not None:
        fig.colorbar(image, ax=axes, label="samples per cell (log scale; white: none)", shrink=0.8)
    fig.suptitle(f"Selected coverage samples ({unit.shape[0]}) in the envelope H, each variable scaled to "
                 "[0, 1] (0: lower bound, 1: upper bound); diagonal: histograms", fontsize=9, y=0.97)
    return fig
