"""PNG plots of the benchmark results (matplotlib, Agg backend, small files)."""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

__all__ = ["plot_convergence", "plot_basin_levels", "plot_basin_variants", "plot_cost", "plot_accuracy",
           "plot_ablations", "plot_views", "plot_sigma_scatter", "SIGMA_NOTE"]

# What the sigma plots show, for captions and reports.
SIGMA_NOTE = ("x: the reported 2-sigma of each result along its own error's direction (sqrt(e^T S e) / |e| of the "
              "3x3 position or rotation block S of its covariance), y: its error. A calibrated 3-D Gaussian puts "
              "74 % of the points below the diagonal (|e| < 2 sigma) and at least 95 % below the dashed line "
              "(|e| < 2.80 sigma, the radius of the 95 % ellipsoid with 3 dof); points far above are over-confident, "
              "far below under-confident.")
_R95_3DOF = 2.7954  # sqrt(chi2_3(0.95))

_LEVEL_COLOURS = {"coarse": "tab:blue", "mid": "tab:orange", "fine": "tab:green"}
_VARIANT_STYLES = {"textured": "-", "colour": "--", "raw": ":"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    _plt().close(fig)
    return path


def plot_convergence(conv: dict, path: Path, title: str) -> Path:
    """Two heatmaps: median final translation (m) and rotation (deg) error per initial error."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, key, unit in zip(axes, ("median_trans_m", "median_rot_deg"), ("m", "deg")):
        M = np.asarray(conv[key])
        im = ax.imshow(M, cmap="viridis_r", aspect="auto", origin="lower")
        ax.set_xticks(range(len(conv["rot_deg"])), [f"{r:g}" for r in conv["rot_deg"]])
        ax.set_yticks(range(len(conv["trans_m"])), [f"{t:g}" for t in conv["trans_m"]])
        ax.set_xlabel("initial rotation error (deg)")
        ax.set_ylabel("initial translation error (m)")
        for (i, j), v in np.ndenumerate(M):
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                    color="white" if v > np.median(M) else "black")
        ax.set_title(f"median final error ({unit})", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"{title}: convergence after {conv['steps']} steps, {conv['seeds']} seed(s) per cell", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_basin_levels(basin: dict, path: Path, title: str, variant: str) -> Path:
    """Fig. 3: score against yaw and sideways offset, one curve per feature level."""
    plt = _plt()
    v = basin["variants"][variant]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, kind, xs, xl in zip(axes, ("yaw", "trans"), (basin["yaw_deg"], basin["trans_m"]),
                                ("yaw offset (deg)", "sideways offset (m)")):
        for lv in ("coarse", "mid", "fine"):
            ax.plot(xs, v[lv][kind], color=_LEVEL_COLOURS[lv], label=lv)
        ax.axvline(0, color="grey", lw=0.5)
        ax.set_xlabel(xl)
        ax.set_ylabel("score (eq. 2, lower is better)")
        ax.legend(fontsize=7)
    fig.suptitle(f"{title}: basin per feature level ({variant} mesh)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_basin_variants(basin: dict, path: Path, title: str) -> Path:
    """Fig. 4: the same curves for textured / colour-only / raw renders, per level."""
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex="row")
    for col, lv in enumerate(("coarse", "mid", "fine")):
        for row, kind, xs, xl in ((0, "yaw", basin["yaw_deg"], "yaw offset (deg)"),
                                  (1, "trans", basin["trans_m"], "sideways offset (m)")):
            ax = axes[row, col]
            for variant, v in basin["variants"].items():
                ax.plot(xs, v[lv][kind], _VARIANT_STYLES.get(variant, "-."), color=_LEVEL_COLOURS[lv],
                        label=variant)
            ax.axvline(0, color="grey", lw=0.5)
            ax.set_xlabel(xl, fontsize=8)
            ax.set_title(f"{lv} level", fontsize=9)
            ax.legend(fontsize=7)
    fig.suptitle(f"{title}: basin for each kind of render (score, lower is better)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_accuracy(acc: dict, path: Path, title: str) -> Path:
    """Per-query errors before and after each preset (log scale)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    names = ["initial"] + list(acc["presets"])
    for ax, key, unit in zip(axes, ("trans_m", "rot_deg"), ("m", "deg")):
        data = [acc["before"][key]] + [acc["presets"][n]["after"][key] for n in acc["presets"]]
        for i, d in enumerate(data):
            ax.scatter(np.full(len(d), i) + np.linspace(-0.15, 0.15, len(d)), np.maximum(d, 1e-4), s=12)
            ax.plot([i - 0.3, i + 0.3], [np.median(d)] * 2, color="k")
        ax.set_xticks(range(len(names)), names)
        ax.set_yscale("log")
        ax.set_ylabel(f"error ({unit})")
    fig.suptitle(f"{title}: errors per query before / after (bar = median)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_ablations(score: dict, beams: dict, backbones: dict | None, path: Path, title: str) -> Path:
    """Median final errors: features vs photometric score, beams, backbones."""
    plt = _plt()
    groups = [("score", {k: score[k] for k in ("features", "photometric")}),
              ("beams", beams["beams"])]
    if backbones:
        groups.append(("backbone", backbones))
    fig, axes = plt.subplots(2, len(groups), figsize=(3.4 * len(groups), 5), squeeze=False)
    for col, (name, d) in enumerate(groups):
        keys = list(d)
        for row, key, unit in ((0, "median_trans_m", "m"), (1, "median_rot_deg", "deg")):
            ax = axes[row, col]
            ax.bar(range(len(keys)), [d[k][key] for k in keys], color="tab:blue")
            ax.set_xticks(range(len(keys)), keys, fontsize=8)
            ax.set_ylabel(f"median error ({unit})", fontsize=8)
            if row == 0:
                ax.set_title(name, fontsize=9)
    fig.suptitle(f"{title}: ablations", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_cost(cost: dict, acc: dict, path: Path, title: str) -> Path:
    """Per-candidate time split per preset; time per step vs candidates and vs resolution."""
    plt = _plt()
    parts = ("render", "features", "score", "other")
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:grey")
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    ax = axes[0]
    names = list(acc["presets"])
    bottom = np.zeros(len(names))
    for p, c in zip(parts, colours):
        v = np.array([acc["presets"][n]["timing"]["per_candidate_s"][p] * 1e3 for n in names])
        ax.bar(range(len(names)), v, bottom=bottom, color=c, label=p)
        bottom += v
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("ms per candidate")
    ax.legend(fontsize=7)
    for ax, key, xl in ((axes[1], "candidates", "candidates per step"), (axes[2], "resolution", "resolution")):
        d = cost[key]
        xs = list(d)
        bottom = np.zeros(len(xs))
        for p, c in zip(parts, colours):
            v = np.array([d[x]["per_step_s"][p] for x in xs])
            ax.bar(range(len(xs)), v, bottom=bottom, color=c, label=p)
            bottom += v
        ax.set_xticks(range(len(xs)), xs, fontsize=8)
        ax.set_xlabel(xl)
        ax.set_ylabel("seconds per step")
    fig.suptitle(f"{title}: cost", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_views(views: dict, path: Path, title: str) -> Path:
    """A row of pictures: the query photo, then renders at the true and initial poses."""
    plt = _plt()
    ims = views["images"]
    fig, axes = plt.subplots(1, len(ims), figsize=(2.6 * len(ims), 2.4))
    for ax, (name, im) in zip(np.atleast_1d(axes), ims.items()):
        ax.imshow(im)
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    fig.suptitle(f"{title}: query and renders (initial pose {views['initial_trans_m']:.2f} m / "
                 f"{views['initial_rot_deg']:.1f} deg off)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_sigma_scatter(groups: dict, path: Path, title: str) -> Path:
    """Error against reported 2-sigma, one column per group (a query set, a bag), rows
    position (m) and rotation (deg), log-log with the diagonal. ``groups``: name -> dict with
    lists ``trans_err_m``, ``trans_sigma_along_m``, ``rot_err_deg``, ``rot_sigma_along_deg`` and
    optionally ``converged`` (filled: converged, x: flagged not converged)."""
    plt = _plt()
    names = list(groups)
    n = max(len(names), 1)
    fig, axes = plt.subplots(2, n, figsize=(2.9 * n + 0.4, 5.8), squeeze=False)
    for col, name in enumerate(names):
        g = groups[name]
        conv = np.asarray(g.get("converged") or [True] * len(g["trans_err_m"]), dtype=bool)
        for row, key, unit in ((0, "trans", "m"), (1, "rot", "deg")):
            ax = axes[row, col]
            err = np.maximum(np.asarray(g[f"{key}_err_{unit}"], dtype=float), 1e-5)
            sig2 = np.maximum(2 * np.asarray(g[f"{key}_sigma_along_{unit}"], dtype=float), 1e-5)
            if err.size:
                ax.scatter(sig2[conv], err[conv], s=14, color="tab:blue", label="converged")
                if np.any(~conv):
                    ax.scatter(sig2[~conv], err[~conv], s=20, marker="x", color="tab:red", label="not converged")
                lo = min(err.min(), sig2.min()) / 2
                hi = max(err.max(), sig2.max()) * 2
                if hi / lo < 30:  # at least 1.5 decades, so that the log axes get labelled ticks
                    mid = np.sqrt(hi * lo)
                    lo, hi = mid / np.sqrt(30), mid * np.sqrt(30)
                xs = np.array([lo, hi])
                ax.plot(xs, xs, color="k", lw=0.8)
                ax.plot(xs, xs * _R95_3DOF / 2, color="k", lw=0.8, ls="--")
                ax.set_xlim(lo, hi)
                ax.set_ylim(lo, hi)
                below = f"{100 * np.mean(err[conv] <= sig2[conv]):.0f} %" if np.any(conv) else "-"
                what = "position" if row == 0 else "rotation"
                ax.set_title((f"{name}\n" if row == 0 else "") + f"{what}: {below} of converged below diagonal",
                             fontsize=7)
            ax.set_xscale("log")
            ax.set_yscale("log")
            from matplotlib.ticker import LogLocator, NullFormatter

            for axis in (ax.xaxis, ax.yaxis):
                axis.set_major_locator(LogLocator(base=10.0, numticks=5))
                axis.set_minor_formatter(NullFormatter())
            ax.set_xlabel(f"reported 2-sigma ({unit})", fontsize=7)
            ax.set_ylabel(f"{'position' if row == 0 else 'rotation'} error ({unit})", fontsize=7)
            ax.tick_params(labelsize=6)
            if col == 0 and row == 0 and err.size:
                ax.legend(fontsize=6, loc="upper left")
    # Wrapped to the figure's width (one column is narrow), with room kept above the axes.
    width_in = fig.get_size_inches()[0]
    lines = textwrap.wrap(f"{title}: error vs reported 2-sigma (line: error = 2 sigma; dashed: 95 % ellipsoid "
                          "radius, 3 dof)", width=max(30, int(width_in * 72 / (9 * 0.6))))
    fig.suptitle("\n".join(lines), fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.028 * len(lines)))
    return _save(fig, path)
