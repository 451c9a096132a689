"""``mcloc evaluate``: compare estimated camera poses with ground truth.

Inputs, each a rosbag2 folder (or its .mcap / .db3 file) or a TUM file
(``stamp tx ty tz qx qy qz qw``, seconds, camera optical frame in map):

* ``--gt``: a bag's ``--gt-topic`` (default /ground_truth; PoseStamped,
  PoseWithCovarianceStamped or Odometry) or a TUM file.
* ``--est``: a TUM file (``mcloc refine-bag``'s ``OUT/poses.tum``) or a bag recorded from the
  node (``--est-topic``, default /mcloc/pose, else /mcloc_node/pose, the node's ``~/pose``
  without namespace; PoseWithCovarianceStamped; its covariances are used for calibration).
* ``--results``: ``results.json`` of ``mcloc refine-bag`` (``{"frames": [{"stamp_ns" or
  "stamp" (s), "covariance": 36 floats or null, ...}]}``, a bare list of such entries is
  accepted too), source of the covariances for a TUM estimate.

Each ground-truth pose is paired with the nearest estimate in time if within ``max_dt_s``.
Outputs in OUT: ``metrics.json``, ``errors_over_time.png``, ``error_cdf.png`` and, where the
estimates have covariances, ``sigma.png`` (each frame's error against the 2-sigma its covariance
reports along the error's direction, position and rotation: over- or under-confidence at a
glance); a short table on stdout. Recalls are given over the paired frames (``recall``) and over all ground-truth frames,
an unpaired one counting as a failure (``recall_all_gt``). Calibration: share of paired frames
whose true pose lies inside the 95 % ellipsoid of the estimate's covariance (0.95 when
calibrated; ``fraction_3dof``: the position block's 95 % ellipsoid, 3 dof); ``null`` with a
reason when no covariance is available.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..bagio import GT_TOPIC, BagError, bag_topics, read_poses
from ..metrics import (CHI2_3DOF_95, CHI2_6DOF_95, THRESHOLDS, mahalanobis_sq, mahalanobis_sq_position, read_tum,
                       recall, reported_sigma, summarize_errors)

__all__ = ["EST_TOPIC", "EST_TOPIC_FALLBACKS", "EvaluateError", "Trajectory", "is_bag", "load_trajectory", "load_results_covariances",
           "associate", "format_table", "main", "add_arguments", "run"]

EST_TOPIC = "/mcloc/pose"
# Tried in turn when the default topic is absent: mcloc_node publishes "~/pose".
EST_TOPIC_FALLBACKS = ("/mcloc_node/pose",)
_OUTPUTS = ("metrics.json", "errors_over_time.png", "error_cdf.png", "sigma.png")


class EvaluateError(ValueError):
    """An input of ``mcloc evaluate`` that cannot be used; the message names it."""


@dataclass
class Trajectory:
    """(N,) stamps in ns (sorted), (N, 4, 4) map_from_cam, optional (N, 6, 6) covariances
    (NaN where a pose has none)."""

    stamps_ns: np.ndarray
    poses: np.ndarray
    covariances: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return int(self.stamps_ns.size)


def is_bag(path: Path) -> bool:
    return (path.is_dir() and (path / "metadata.yaml").exists()) or path.suffix in (".mcap", ".db3")


def load_trajectory(path: str | Path, topic: str) -> Trajectory:
    """A bag topic (with covariances where the messages carry them) or a TUM file."""
    path = Path(path)
    if not path.exists():
        raise EvaluateError(f"no such file or bag: '{path}'")
    if is_bag(path):
        try:
            poses = read_poses(path, topic)
        except BagError as err:
            raise EvaluateError(str(err)) from err
        stamps = np.array([p.stamp_ns for p in poses], dtype=np.int64)
        T = np.array([p.world_from_cam for p in poses], dtype=float).reshape(-1, 4, 4)
        covs = None
        if any(p.covariance is not None for p in poses):
            covs = np.stack([p.covariance if p.covariance is not None else np.full((6, 6), np.nan) for p in poses])
        return Trajectory(stamps, T, covs, f"{path} {topic}")
    try:
        stamps_s, T = read_tum(path)
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise EvaluateError(f"cannot read TUM file '{path}': {err}") from err
    order = np.argsort(stamps_s, kind="stable")
    return Trajectory(np.round(stamps_s[order] * 1e9).astype(np.int64), T[order], None, str(path))


def load_results_covariances(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """results.json -> ((M,) stamps in ns, (M, 6, 6) covariances) of the entries that have one."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise EvaluateError(f"cannot read results file '{path}': {err}") from err
    entries = doc.get("frames") if isinstance(doc, dict) else doc
    if not isinstance(entries, list):
        raise EvaluateError(f"results file '{path}': expected {{\"frames\": [...]}} or a list of frame entries")
    stamps, covs = [], []
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or e.get("covariance") is None:
            continue
        try:
            stamp = int(e["stamp_ns"]) if "stamp_ns" in e else int(round(float(e["stamp"]) * 1e9))
            c = np.asarray(e["covariance"], dtype=float).reshape(6, 6)
        except (KeyError, TypeError, ValueError) as err:
            raise EvaluateError(f"results file '{path}' frame {i}: needs 'stamp_ns' or 'stamp' and a 36-float "
                                f"'covariance': {err}") from err
        stamps.append(stamp)
        covs.append(c)
    return np.array(stamps, dtype=np.int64), np.array(covs, dtype=float).reshape(-1, 6, 6)


def associate(gt_ns: np.ndarray, est_ns: np.ndarray, max_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (gt_i, est_j): for each ground-truth stamp the nearest estimate stamp within
    ``max_dt_s`` (both arrays sorted, ns)."""
    gt_ns, est_ns = np.asarray(gt_ns, dtype=np.int64), np.asarray(est_ns, dtype=np.int64)
    if est_ns.size == 0 or gt_ns.size == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    j = np.clip(np.searchsorted(est_ns, gt_ns), 1, est_ns.size - 1) if est_ns.size > 1 else np.zeros_like(gt_ns)
    if est_ns.size > 1:
        left = j - 1
        j = np.where(np.abs(est_ns[left] - gt_ns) <= np.abs(est_ns[j] - gt_ns), left, j)
    ok = np.abs(est_ns[j] - gt_ns) <= int(round(max_dt_s * 1e9))
    return np.nonzero(ok)[0], j[ok]


def _check_out(out: Path, overwrite: bool) -> None:
    existing = [out / n for n in _OUTPUTS if (out / n).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"'{existing[0]}' exists; pass --overwrite to replace it")


def _load_estimate(est: str | Path, est_topic: str) -> Trajectory:
    """The estimate: a TUM file, or a bag's ``est_topic`` (the default topic falls back to
    the node's other pose topic names when the bag lacks it)."""
    est_p = Path(est)
    if est_topic == EST_TOPIC and est_p.exists() and is_bag(est_p):
        try:
            have = bag_topics(est_p)
        except BagError as err:
            raise EvaluateError(str(err)) from err
        if EST_TOPIC not in have:
            est_topic = next((t for t in EST_TOPIC_FALLBACKS if t in have), est_topic)
    return load_trajectory(est, est_topic)


def _paired_covariances(e: Trajectory, ej: np.ndarray, results: str | Path | None
                        ) -> tuple[np.ndarray | None, str | None]:
    """(P, 6, 6) covariances of the paired estimates ``e[ej]`` (NaN where a results entry has
    none) from the estimate's messages or ``results``, and where they came from; (None, None)
    without either."""
    covs, cov_source = None, None
    if e.covariances is not None:
        covs, cov_source = e.covariances[ej], f"{e.source} messages"
    elif results is not None:
        r_ns, r_cov = load_results_covariances(results)
        covs = np.full((ej.size, 6, 6), np.nan)
        if r_ns.size:
            order = np.argsort(r_ns, kind="stable")
            r_ns, r_cov = r_ns[order], r_cov[order]
            # Covariance of the results entry at the estimate's own stamp (1 us tolerance).
            ei, rj = associate(e.stamps_ns[ej], r_ns, 1e-6)
            covs[ei] = r_cov[rj]
        cov_source = str(results)
    return covs, cov_source


def _calibration(e: Trajectory, g: Trajectory, gi: np.ndarray, ej: np.ndarray, covs: np.ndarray | None,
                 cov_source: str | None, results: str | Path | None
                 ) -> tuple[dict[str, Any], np.ndarray, dict[str, Any] | None]:
    """The calibration record of metrics.json, the squared 6-dof Mahalanobis distance per
    paired frame (NaN without a covariance) and the reported sigmas (None without covariances)."""
    calib: dict[str, Any] = {"fraction": None, "n": 0, "source": cov_source, "reason": None,
                             "chi2_6dof_95": CHI2_6DOF_95}
    d2_all = np.full(gi.size, np.nan)
    sigma = None
    if covs is None:
        calib["reason"] = ("no covariances: the estimate is a TUM file and no --results was given"
                           if results is None else "no covariances")
    else:
        have = np.all(np.isfinite(covs.reshape(-1, 36)), axis=1) if covs.size else np.zeros(0, bool)
        if not np.any(have):
            calib["reason"] = f"no paired frame has a covariance in {cov_source}"
        else:
            try:
                d2 = mahalanobis_sq(e.poses[ej][have], g.poses[gi][have], covs[have])
            except np.linalg.LinAlgError as err:
                raise EvaluateError(f"singular covariance in {cov_source}: {err}") from err
            d2_all[have] = d2
            d3 = mahalanobis_sq_position(e.poses[ej][have], g.poses[gi][have], covs[have])
            calib.update(fraction=float(np.mean(d2 <= CHI2_6DOF_95)), n=int(have.sum()),
                         median_mahalanobis_sq=float(np.median(d2)),
                         fraction_3dof=float(np.mean(d3 <= CHI2_3DOF_95)), chi2_3dof_95=CHI2_3DOF_95)
            sigma = reported_sigma(e.poses[ej][have], g.poses[gi][have], covs[have])
    return calib, d2_all, sigma


def main(
    gt: str | Path,
    est: str | Path,
    out: str | Path,
    max_dt_s: float = 0.02,
    results: str | Path | None = None,
    est_topic: str = EST_TOPIC,
    gt_topic: str = GT_TOPIC,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Evaluate ``est`` against ``gt``; writes OUT/metrics.json and the two PNG plots and
    returns the metrics dict. Raises EvaluateError for unusable inputs, FileExistsError when
    outputs exist and ``overwrite`` is False."""
    out = Path(out)
    if not (max_dt_s >= 0):
        raise EvaluateError(f"max_dt_s must be >= 0, got {max_dt_s!r}")
    _check_out(out, overwrite)
    g = load_trajectory(gt, gt_topic)
    e = _load_estimate(est, est_topic)
    if len(g) == 0:
        raise EvaluateError(f"ground truth {g.source} holds no poses")
    gi, ej = associate(g.stamps_ns, e.stamps_ns, max_dt_s)

    covs, cov_source = _paired_covariances(e, ej, results)

    summ = summarize_errors(e.poses[ej], g.poses[gi]) if gi.size else summarize_errors(
        np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))
    t_err, r_err = np.asarray(summ["trans_m"]), np.asarray(summ["rot_deg"])
    full_t = np.full(len(g), np.inf)
    full_r = np.full(len(g), np.inf)
    full_t[gi], full_r[gi] = t_err, r_err
    keys = list(summ["recall"])

    calib, d2_all, sigma = _calibration(e, g, gi, ej, covs, cov_source, results)

    metrics: dict[str, Any] = {
        "gt": g.source,
        "est": e.source,
        "max_dt_s": float(max_dt_s),
        "n_gt": len(g),
        "n_est": len(e),
        "n_paired": int(gi.size),
        "fraction_with_pose": float(gi.size / len(g)),
        "median_trans_m": summ["median_trans_m"],
        "median_rot_deg": summ["median_rot_deg"],
        "mean_trans_m": float(np.mean(t_err)) if t_err.size else math.nan,
        "mean_rot_deg": float(np.mean(r_err)) if r_err.size else math.nan,
        "thresholds": [list(t) for t in THRESHOLDS],
        "recall": summ["recall"],
        "recall_all_gt": dict(zip(keys, recall(full_t, full_r))),
        "calibration": calib,
        "frames": {
            "gt_stamp": (g.stamps_ns[gi] * 1e-9).tolist(),
            "est_stamp": (e.stamps_ns[ej] * 1e-9).tolist(),
            "trans_m": t_err.tolist(),
            "rot_deg": r_err.tolist(),
            "mahalanobis_sq": [None if not np.isfinite(v) else float(v) for v in d2_all],
            "unpaired_gt_stamp": (np.delete(g.stamps_ns, gi) * 1e-9).tolist(),
        },
    }
    if sigma is not None:
        # Per frame with a covariance (in the order of the paired frames that have one).
        metrics["frames"]["reported_sigma"] = {k: v for k, v in sigma.items() if "sigma" in k}
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=1))
    _plot(g, gi, t_err, r_err, out)
    if sigma is not None:
        from ..analysis.plots import plot_sigma_scatter

        plot_sigma_scatter({f"{calib['n']} frames with a covariance": sigma}, out / "sigma.png", Path(str(est)).name)
    return metrics


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return x


def _plot(g: Trajectory, gi: np.ndarray, t_err: np.ndarray, r_err: np.ndarray, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = g.stamps_ns[0]
    t = (g.stamps_ns[gi] - t0) * 1e-9
    missing = (np.delete(g.stamps_ns, gi) - t0) * 1e-9
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for ax, err, unit, k in ((axes[0], t_err, "m", 0), (axes[1], r_err, "deg", 1)):
        ax.plot(t, err, ".-", lw=1, ms=4)
        for th in THRESHOLDS[:2]:
            ax.axhline(th[k], color="grey", ls="--", lw=0.8)
        if missing.size:
            ax.plot(missing, np.zeros_like(missing), "rx", ms=5, label="no pose")
            ax.legend(loc="upper right")
        ax.set_ylabel(f"{'translation' if k == 0 else 'rotation'} error [{unit}]")
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("time since first ground truth [s]")
    axes[0].set_title(f"errors over time ({gi.size}/{len(g)} frames with a pose)")
    fig.tight_layout()
    fig.savefig(out / "errors_over_time.png", dpi=100)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    n_gt = len(g)
    for ax, err, unit, k in ((axes[0], t_err, "m", 0), (axes[1], r_err, "deg", 1)):
        s = np.sort(err)
        if s.size:
            ax.step(s, np.arange(1, s.size + 1) / n_gt, where="post")  # share of all gt frames
        for th in THRESHOLDS:
            ax.axvline(th[k], color="grey", ls="--", lw=0.8)
        ax.set_xscale("log" if s.size and s.max() > 0 and s.min() > 0 else "linear")
        ax.set_ylim(0, 1)
        ax.set_xlabel(f"{'translation' if k == 0 else 'rotation'} error [{unit}]")
        ax.set_ylabel("fraction of ground-truth frames")
        ax.grid(alpha=0.3)
    fig.suptitle("error CDF (dashed: recall thresholds)")
    fig.tight_layout()
    fig.savefig(out / "error_cdf.png", dpi=100)
    plt.close(fig)


def format_table(m: dict[str, Any]) -> str:
    """A short human-readable summary of a metrics dict."""
    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)

    lines = [
        f"ground truth {m['n_gt']:6d}   estimates {m['n_est']:6d}   paired {m['n_paired']:6d} "
        f"({100 * m['fraction_with_pose']:.1f} % of gt, max dt {m['max_dt_s']:g} s)",
        f"median error  {f(m['median_trans_m'], '.3f')} m  {f(m['median_rot_deg'], '.2f')} deg",
        "recall        " + "   ".join(f"{k}: {f(v, '.3f')} (all gt {f(m['recall_all_gt'][k], '.3f')})"
                                       for k, v in m["recall"].items()),
    ]
    c = m["calibration"]
    lines.append(f"calibration   {f(c['fraction'], '.3f')} inside the 95 % ellipsoid (n={c['n']}; position only "
                 f"{f(c.get('fraction_3dof'), '.3f')})"
                 if c["fraction"] is not None else f"calibration   unavailable: {c['reason']}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", type=Path, required=True, help="ground truth: bag or TUM file")
    parser.add_argument("--est", type=Path, required=True, help="estimate: TUM file or bag")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--max-dt-s", type=float, default=0.02, help="largest stamp difference for a pair")
    parser.add_argument("--results", type=Path, default=None, help="results.json of refine-bag (covariances)")
    parser.add_argument("--est-topic", default=EST_TOPIC, help="pose topic of an estimate bag")
    parser.add_argument("--gt-topic", default=GT_TOPIC, help="pose topic of a ground-truth bag")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def run(args: argparse.Namespace) -> int:
    try:
        m = main(args.gt, args.est, args.out, max_dt_s=args.max_dt_s, results=args.results,
                 est_topic=args.est_topic, gt_topic=args.gt_topic, overwrite=args.overwrite)
    except (EvaluateError, FileExistsError) as err:
        print(f"mcloc evaluate: error: {err}", file=sys.stderr)
        return 2
    print(format_table(m))
    sig = ", " + str(args.out / "sigma.png") if m["calibration"]["fraction"] is not None else ""
    print(f"wrote {args.out / 'metrics.json'}, {args.out / 'errors_over_time.png'}, {args.out / 'error_cdf.png'}{sig}")
    return 0
