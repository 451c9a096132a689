"""Today's figures: one run of the benchmarks, one page (``docs/RESULTS.md``).

    python benchmarks/results.py [--work runs/results_work] [--n N] [--sets sun3d_q03,street,...]
    python benchmarks/results.py --only-render      # the page again from the rows in runs/results/

1. Makes what is missing under ``--work``: the real meshes (``mcloc mesh-from-rgbd
   --exclude-every 5`` over ``--data``'s SUN3D study room, fragment 2, and TUM fr3 teddy), their
   query sets (``mcloc make-queries``: ``q03`` from exactly 0.3 m / 10 deg, ``q01`` from 0.1 m /
   5 deg with a bag, both without prior covariance), the synthetic street and room (``mcloc
   make-scene``) and a 12-frame street bag (``mcloc make-bag``).
2. Runs the harnesses as subprocesses, one set at a time: ``benchmarks/bench_truth.py`` for a
   query set, ``mcloc refine-bag`` then ``mcloc evaluate`` for a bag. Raw rows go to
   ``--out`` (``runs/results/``, ignored by git), each with a ``KEY.meta.json`` stamp: the
   commit it measured, the date, the machine and the command.
3. Draws the page's plots into ``docs/results/`` and renders ``docs/RESULTS.md`` from the
   rows (``--only-render`` does only this).

The failure and recall thresholds are bench_truth's: a failure is an error above 10 cm or 5 deg;
recall counts errors within (5 cm, 5 deg).
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHI2_6DOF_95 = 12.5916  # mcloc_ros.metrics.CHI2_6DOF_95 (not imported: rendering needs no torch)
FAIL_M, FAIL_DEG = 0.10, 5.0
REC_M, REC_DEG = 0.05, 5.0


@dataclass(frozen=True)
class QuerySet:
    """A query set run through ``bench_truth.py``: paths relative to ``--work``."""

    key: str
    group: str        # "real" or "synthetic"
    label: str        # scene name on the page
    start: str        # start error, as on the page
    mesh: str
    queries: str
    preset: str


@dataclass(frozen=True)
class BagSet:
    """A bag run through ``mcloc refine-bag`` and ``mcloc evaluate``; ``up`` from the queries
    file beside the bag when it has one, else ``up_default``."""

    key: str
    group: str
    label: str
    start: str
    mesh: str
    bag: str
    up_default: str = "z"


QUERY_SETS = (
    QuerySet("sun3d_q03", "real", "SUN3D study room", "0.3 m / 10 deg", "sun3d/mesh.ply", "sun3d/q03/queries.json",
             "standalone"),
    QuerySet("tum_q03", "real", "TUM fr3 teddy", "0.3 m / 10 deg", "tum/mesh.ply", "tum/q03/queries.json",
             "standalone"),
    QuerySet("sun3d_q01", "real", "SUN3D study room", "0.1 m / 5 deg", "sun3d/mesh.ply", "sun3d/q01/queries.json",
             "refine"),
    QuerySet("tum_q01", "real", "TUM fr3 teddy", "0.1 m / 5 deg", "tum/mesh.ply", "tum/q01/queries.json", "refine"),
    # Novel viewpoints (issue 38): mesh from the first half of the trajectory, 12-13 queries spread
    # over the second half; from 0.3 m / 10 deg and from the nearest mapping frame's pose.
    QuerySet("sun3d_split_q03", "real", "SUN3D study room, split", "0.3 m / 10 deg", "sun3d_split/mesh.ply",
             "sun3d_split/q03/queries.json", "standalone"),
    QuerySet("tum_split_q03", "real", "TUM fr3 teddy, split", "0.3 m / 10 deg", "tum_split/mesh.ply",
             "tum_split/q03/queries.json", "standalone"),
    # The same queries with their truth registered to the map (make-queries --truth map): SUN3D's
    # poses come from its own reconstruction and drift off the half they were not fused from.
    QuerySet("sun3d_split_map_q03", "real", "SUN3D study room, split, truth registered to the map",
             "0.3 m / 10 deg", "sun3d_split/mesh.ply", "sun3d_split/q03_map/queries.json", "standalone"),
    QuerySet("sun3d_split_near", "real", "SUN3D study room, split", "nearest mapping frame", "sun3d_split/mesh.ply",
             "sun3d_split/near/queries.json", "standalone"),
    QuerySet("tum_split_near", "real", "TUM fr3 teddy, split", "nearest mapping frame", "tum_split/mesh.ply",
             "tum_split/near/queries.json", "standalone"),
    QuerySet("sun3d_near", "real", "SUN3D study room", "nearest mapping frame", "sun3d/mesh.ply",
             "sun3d/near/queries.json", "standalone"),
    QuerySet("tum_near", "real", "TUM fr3 teddy", "nearest mapping frame", "tum/mesh.ply", "tum/near/queries.json",
             "standalone"),
    QuerySet("street", "synthetic", "street", "1.5 m / 10 deg", "street/mesh.glb", "street/queries.json",
             "standalone"),
    QuerySet("room", "synthetic", "room", "1.5 m / 10 deg", "room/mesh.glb", "room/queries.json", "standalone"),
)
BAG_SETS = (
    BagSet("sun3d_bag", "real", "SUN3D study room", "priors 0.1 m / 5 deg, every 7th frame", "sun3d/mesh.ply",
           "sun3d/q01/bag"),
    BagSet("tum_bag", "real", "TUM fr3 teddy", "priors 0.1 m / 5 deg, every 4th frame", "tum/mesh.ply",
           "tum/q01/bag"),
    BagSet("sun3d_split_bag", "real", "SUN3D study room, split", "priors 0.1 m / 5 deg, every 7th frame",
           "sun3d_split/mesh.ply", "sun3d_split/q01/bag"),
    BagSet("tum_split_bag", "real", "TUM fr3 teddy, split", "priors 0.1 m / 5 deg, every 4th frame",
           "tum_split/mesh.ply", "tum_split/q01/bag"),
    BagSet("street_bag", "synthetic", "street", "make-bag priors", "street/mesh.glb", "bag"),
)


@dataclass(frozen=True)
class SoakSet:
    """A 10-minute soak of the node (``scripts/soak.py``), its minutes counted from the first pose."""

    key: str
    mode: str         # "street" or "bag"
    label: str
    domain_id: int
    args: tuple[str, ...] = ()    # beyond --mode and --domain-id ({work}: the --work folder)


SOAK_MINUTES = 10.0
SOAK_SETS = (
    SoakSet("soak_street", "street", "street fused from simulated RGB-D, shifted renders at 30 Hz", 73,
            ("--minutes", f"{SOAK_MINUTES:g}", "--after-first-pose", "--work", "{work}/soak")),
    SoakSet("soak_bag", "bag", "SUN3D bag looped (mcloc play --loop --loop-stamps continue)", 74,
            ("--minutes", f"{SOAK_MINUTES:g}", "--after-first-pose", "--work", "{work}/soak")),
    # The held-out check: a real 640x480 bag played once at 0.1x (a frame every 1.75 s) must get a
    # pose for (almost) every frame, its first relocalization's backlog included.
    SoakSet("soak_heldout", "bag", "TUM fr3 teddy held-out frames, 640x480, played once at 0.1x", 75,
            ("--bag", "{work}/tum/q01_vga/bag", "--mesh", "{work}/tum/mesh.ply", "--rate", "0.1", "--once",
             "--minutes", "5", "--relocalize-every", "0")),
)
ALL_KEYS = tuple(s.key for s in QUERY_SETS + BAG_SETS + SOAK_SETS)

# What step 1 runs for a missing path (relative to --work). The bag of q01 has no odometry and a
# prior on every 4th (TUM: 1.3 s) or 7th (SUN3D) held-out frame, as a retrieval node that answers
# now and then (issue 7's bags).
REAL_FRAMES = {"sun3d": "sun3d_studyroom/fragment-2-rgbd-frames", "tum": "tum_fr3_teddy"}
Q03_ARGS = ["--trans-m", "0.3", "--rot-deg", "10", "--no-prior-covariance"]
Q01_ARGS = ["--trans-m", "0.1", "--rot-deg", "5", "--no-prior-covariance", "--bag"]
BAG_PRIOR_EVERY = {"sun3d": 7, "tum": 4}
NEAR_ARGS = ["--start", "nearest-mapping", "--no-prior-covariance"]
# The novel-viewpoint split: mapping frames, query frames, bag frames (positions in the sequence's
# frame order: SUN3D fragment 2 has 50 posed frames, TUM teddy 188).
SPLIT_USE = {"sun3d": ("0:25", "25:50:2", "25:50"), "tum": ("0:94", "94:188:8", "94:188")}
STREET_BAG_FRAMES = 12


def make_steps(work: Path, data: Path) -> list[tuple[Path, list[str]]]:
    """(path that must exist, the command that makes it) in order."""
    steps: list[tuple[Path, list[str]]] = []
    for scene, frames in REAL_FRAMES.items():
        mesh = work / scene / "mesh.ply"
        steps.append((mesh, ["mcloc", "mesh-from-rgbd", "--frames", str(data / frames), "--out", str(mesh),
                             "--exclude-every", "5", "--no-progress"]))
        q01 = Q01_ARGS + ["--bag-prior-every", str(BAG_PRIOR_EVERY[scene])]
        subs = [("q03", Q03_ARGS), ("q01", q01)]
        if scene == "tum":   # soak_heldout's bag: the q01 frames at full size, with odometry
            subs.append(("q01_vga", [*q01, "--bag-odom-drift", "1", "--width", "640", "--height", "480"]))
        for sub, extra in subs:
            steps.append((work / scene / sub / "queries.json",
                          ["mcloc", "make-queries", "--mesh-info", f"{mesh}.json", "--out", str(work / scene / sub),
                           *extra, "--no-progress"]))
        steps.append((work / scene / "near" / "queries.json",
                      ["mcloc", "make-queries", "--mesh-info", f"{mesh}.json", "--out", str(work / scene / "near"),
                       *NEAR_ARGS, "--no-progress"]))
        fuse, queries, bag = SPLIT_USE[scene]
        split = work / f"{scene}_split"
        steps.append((split / "mesh.ply", ["mcloc", "mesh-from-rgbd", "--frames", str(data / frames), "--out",
                                           str(split / "mesh.ply"), "--use", fuse, "--no-progress"]))
        subs = [("q03", [*Q03_ARGS, "--use", queries]), ("near", [*NEAR_ARGS, "--use", queries]),
                ("q01", [*q01, "--use", bag])]
        if scene == "sun3d":
            subs.append(("q03_map", [*Q03_ARGS, "--use", queries, "--truth", "map"]))
        for sub, extra in subs:
            steps.append((split / sub / "queries.json",
                          ["mcloc", "make-queries", "--mesh-info", f"{split / 'mesh.ply'}.json", "--out",
                           str(split / sub), *extra, "--no-progress"]))
    for kind in ("street", "room"):
        steps.append((work / kind / "queries.json",
                      ["mcloc", "make-scene", "--kind", kind, "--out", str(work / kind), "--no-progress"]))
    steps.append((work / "bag" / "metadata.yaml",
                  ["mcloc", "make-bag", "--scene", str(work / "street"), "--out", str(work / "bag"),
                   "--frames", str(STREET_BAG_FRAMES)]))
    return steps


def needed(keys: set[str], path: Path, work: Path) -> bool:
    """Whether a step's output is needed by the selected sets: a set's mesh, queries or bag is
    the output or lies beside it (make-queries writes queries.json and bag/ in one folder)."""
    want = [work / s.mesh for s in QUERY_SETS + BAG_SETS if s.key in keys]
    want += [work / s.queries for s in QUERY_SETS if s.key in keys]
    want += [work / b.bag for b in BAG_SETS if b.key in keys]
    want += [Path(a.format(work=work)) for k in SOAK_SETS if k.key in keys for a in k.args if a.startswith("{work}")]
    return any(w == path or w.parent == path.parent or w == path.parent for w in want)


def run(cmd: list[str], log: Path) -> None:
    """Run ``cmd`` in the repository root, its output appended to ``log``; stop on failure.
    ``mcloc`` is the one beside this Python (the venv's) when there is one."""
    if cmd[0] == "mcloc" and (Path(sys.executable).parent / "mcloc").is_file():
        cmd = [str(Path(sys.executable).parent / "mcloc"), *cmd[1:]]
    print("+", shlex.join(cmd), flush=True)
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        f.write(f"\n+ {shlex.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc:
        raise SystemExit(f"failed ({rc}): {shlex.join(cmd)}; see {log}")


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()


def machine() -> str:
    """CPU model, cores, GPU if any, torch version."""
    from mcloc_ros.tools.bench import cpu_model

    cpu = cpu_model()
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
        tv = f"torch {torch.__version__} ({torch.get_num_threads()} threads)"
    except ImportError:
        gpu, tv = "GPU unknown", "torch not importable"
    return f"{cpu}, {os.cpu_count()} cores, {gpu}, {tv}, Python {platform.python_version()}"


def stamp(command: str, mach: str) -> dict:
    dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", "mcloc_ros", "benchmarks"))
    return {"commit": git("rev-parse", "--short", "HEAD"), "dirty": dirty,
            "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": mach, "command": command, "load_1min": round(os.getloadavg()[0], 2)}


def run_sets(keys: list[str], work: Path, out: Path, n: int | None, command: str, made: list[str]) -> None:
    """Step 2: each selected set's rows and its meta stamp (``made``: step 1's commands of this run;
    what else the sets read was found in ``work``)."""
    from mcloc_ros.queries import bag_up_axis

    mach = machine()
    log = out / "results.log"
    py = sys.executable
    for s in QUERY_SETS:
        if s.key not in keys:
            continue
        meta = {**stamp(command, mach), "work": str(work), "made": made}
        cmd = [py, "benchmarks/bench_truth.py", "--set", f"{s.key}:{work / s.mesh}:{work / s.queries}",
               "--preset", s.preset, "--json", str(out / f"{s.key}.json"), "--plot", str(out / f"{s.key}.png")]
        if n:
            cmd += ["--n", str(n)]
        run(cmd, log)
        (out / f"{s.key}.meta.json").write_text(json.dumps({**meta, "run": shlex.join(cmd)}, indent=1))
    for b in BAG_SETS:
        if b.key not in keys:
            continue
        meta = {**stamp(command, mach), "work": str(work), "made": made}
        bag, dst = work / b.bag, out / b.key
        cmd = ["mcloc", "refine-bag", "--mesh", str(work / b.mesh), "--bag", str(bag), "--out", str(dst),
               "--up-axis", bag_up_axis(bag, b.up_default), "--overwrite"]
        if n:
            cmd += ["--max-frames", str(n)]
        run(cmd, log)
        ev = ["mcloc", "evaluate", "--gt", str(bag), "--est", str(dst / "poses.tum"), "--results",
              str(dst / "results.json"), "--out", str(dst / "eval"), "--overwrite"]
        run(ev, log)
        (out / f"{b.key}.meta.json").write_text(
            json.dumps({**meta, "run": shlex.join(cmd) + " && " + shlex.join(ev)}, indent=1))
    for k in SOAK_SETS:
        if k.key not in keys:
            continue
        meta = {**stamp(command, mach), "work": str(work), "made": made}
        cmd = [py, "scripts/soak.py", "--mode", k.mode, *(a.format(work=work) for a in k.args),
               "--domain-id", str(k.domain_id), "--out", str(out / k.key)]
        run(cmd, log)
        (out / f"{k.key}.meta.json").write_text(json.dumps({**meta, "run": shlex.join(cmd)}, indent=1))


# ---- rows -> figures ------------------------------------------------------------------------

@dataclass
class Row:
    """One set's figures on the page (NaN where a figure does not apply)."""

    key: str
    group: str
    label: str
    start: str
    preset: str
    n: int
    median_cm: float
    median_deg: float
    recall: float            # share within (5 cm, 5 deg), all queries (bags: published frames)
    converged: int           # bags: published
    failures: int            # error > 10 cm or > 5 deg (bags: among the published)
    flagged: int             # failures flagged not converged (bags: NaN)
    inside: int              # converged (published) inside their 95 % ellipsoid
    inside_of: int
    median_d2: float         # median Mahalanobis distance^2 of the converged (6 dof; calibrated: 5.35)
    seconds: float           # median s a query (a refined frame)
    errors_cm: list[float]
    errors_deg: list[float]
    meta: dict


def query_row(s: QuerySet, out: Path) -> Row | None:
    f = out / f"{s.key}.json"
    if not f.is_file():
        return None
    doc = json.loads(f.read_text())
    rows = doc["sets"].get(s.key, {}).get("rows", [])
    if not rows:
        return None
    t1 = np.array([r["t1"] for r in rows])
    r1 = np.array([r["r1"] for r in rows])
    conv = np.array([bool(r["converged"]) for r in rows])
    d2 = np.array([r["d2"] for r in rows])
    fail = (t1 > FAIL_M) | (r1 > FAIL_DEG)
    return Row(s.key, s.group, s.label, s.start, doc.get("preset", s.preset), len(rows),
               100 * float(np.median(t1)), float(np.median(r1)), float(np.mean((t1 <= REC_M) & (r1 <= REC_DEG))),
               int(conv.sum()), int(fail.sum()), int((fail & ~conv).sum()),
               int((d2[conv] <= CHI2_6DOF_95).sum()), int(conv.sum()),
               float(np.median(d2[conv])) if conv.any() else math.nan,
               float(np.median([r["seconds"] for r in rows])),
               (100 * t1).tolist(), r1.tolist(), read_meta(out, s.key))


def bag_row(b: BagSet, out: Path) -> Row | None:
    m, r = out / b.key / "eval" / "metrics.json", out / b.key / "results.json"
    if not (m.is_file() and r.is_file()):
        return None
    met, res = json.loads(m.read_text()), json.loads(r.read_text())
    t = np.array(met["frames"]["trans_m"], dtype=float)
    rd = np.array(met["frames"]["rot_deg"], dtype=float)
    fail = (t > FAIL_M) | (rd > FAIL_DEG)
    cal = met["calibration"]
    summ = res["summary"]
    presets = sorted({f["preset"] for f in res["frames"] if f.get("preset")})
    d2 = [v for v in met["frames"]["mahalanobis_sq"] if v is not None]
    return Row(b.key, b.group, b.label, b.start, "+".join(presets), int(summ["frames"]),
               100 * float(np.median(t)) if t.size else math.nan, float(np.median(rd)) if rd.size else math.nan,
               float(np.mean((t <= REC_M) & (rd <= REC_DEG))) if t.size else math.nan,
               int(summ["published"]), int(fail.sum()), -1,
               int(round((cal["fraction"] or 0.0) * cal["n"])), int(cal["n"]),
               float(np.median(d2)) if d2 else math.nan, float(summ["median_seconds"]),
               (100 * t).tolist(), rd.tolist(), read_meta(out, b.key))


def read_meta(out: Path, key: str) -> dict:
    f = out / f"{key}.meta.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def collect(out: Path) -> list[Row]:
    rows = [query_row(s, out) for s in QUERY_SETS] + [bag_row(b, out) for b in BAG_SETS]
    return [r for r in rows if r is not None]


# ---- plots ----------------------------------------------------------------------------------

def plot_accuracy(rows: list[Row], path: Path) -> None:
    """Error CDFs per set: translation (cm) and rotation (deg), log x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for r in rows:
        style = "-" if r.group == "real" else "--"
        for ax, e in zip(axes, (r.errors_cm, r.errors_deg)):
            v = np.sort(np.maximum(np.asarray(e, float), 1e-3))
            y = np.arange(v.size + 1) / v.size
            ax.step(np.concatenate([v[:1], v]), y, style, where="post", marker=".", label=f"{r.key} ({r.n})")
    for ax, unit, thr in zip(axes, ("translation error (cm)", "rotation error (deg)"), (100 * REC_M, REC_DEG)):
        ax.set_xscale("log")
        ax.axvline(thr, color="grey", lw=0.8, ls=":")
        ax.set_xlabel(unit)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share of queries")
    axes[1].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_speed(rows: list[Row], path: Path) -> None:
    """Median seconds a query against median translation error, one point per set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    for r in rows:
        ax.scatter(r.seconds, max(r.median_cm, 1e-2), marker="o" if r.group == "real" else "s")
        ax.annotate(r.key, (r.seconds, max(r.median_cm, 1e-2)), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("median s a query (bags: a refined frame)")
    ax.set_ylabel("median translation error (cm)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_calibration(out: Path, path: Path) -> bool:
    """bench_truth's error-against-2-sigma plot over every query set's rows."""
    files = [str(out / f"{s.key}.json") for s in QUERY_SETS if (out / f"{s.key}.json").is_file()]
    if not files:
        return False
    run([sys.executable, "benchmarks/bench_truth.py", "--replot", *files, "--plot", str(path)], out / "results.log")
    return True


# ---- the page -------------------------------------------------------------------------------

def pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.0f} %"


def num(v: float, fmt: str) -> str:
    return "-" if not math.isfinite(v) else format(v, fmt)


def table(rows: list[Row]) -> list[str]:
    head = ("| set | start | preset | n | median | within (5 cm, 5 deg) | converged (bags: published) "
            "| failures (flagged) | inside 95 % | s / query |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        flagged = f"{r.failures} ({r.flagged})" if r.flagged >= 0 else f"{r.failures} published"
        lines.append(f"| {r.label} (`{r.key}`) | {r.start} | {r.preset} | {r.n} | {num(r.median_cm, '.1f')} cm / "
                     f"{num(r.median_deg, '.2f')} deg | {pct(r.recall)} | {r.converged} / {r.n} | {flagged} | "
                     f"{r.inside} / {r.inside_of} | {num(r.seconds, '.1f')} |")
    return lines


def header(rows: list[Row], placeholder: bool) -> list[str]:
    metas = [r.meta for r in rows if r.meta]
    commits = sorted({m["commit"] + ("+dirty" if m.get("dirty") else "") for m in metas})
    dates = sorted(m["date"] for m in metas)
    machines = sorted({m["machine"] for m in metas})
    commands = sorted({m["command"] for m in metas})
    loads = [m["load_1min"] for m in metas if "load_1min" in m]
    out = ["# Results", ""]
    if placeholder:
        out += ["**(placeholder run, n=1: these figures only prove the pipeline; the real page is the same "
                "command without `--n 1`.)**", ""]
    out += [f"Measured at commit **{', '.join(commits) or 'unknown'}** on {dates[0] if dates else '?'}"
            + (f" to {dates[-1]}" if len(dates) > 1 else "") + ".",
            f"Machine: {'; '.join(machines) or 'unknown'}.",
            "Command: " + ("; ".join(f"`{c}`" for c in commands) or "unknown") + "."]
    if loads:
        out.append(f"Load average (1 min) as each set started: {min(loads):.1f} to {max(loads):.1f}"
                   f" (above the core count, the times are inflated by other jobs).")
    out.append("")
    return out


def render(out: Path, page: Path, plots: Path, draw: bool = True) -> None:
    """Step 3: plots into ``plots`` and the page."""
    rows = collect(out)
    placeholder = bool(rows) and max(r.n for r in rows) <= 1
    lines = header(rows, placeholder)
    if not rows:
        lines += ["No rows yet: run `python benchmarks/results.py`.", ""]
        page.write_text(wrap(lines))
        return
    rel = os.path.relpath(plots, page.parent)
    real = [r for r in rows if r.group == "real"]
    synth = [r for r in rows if r.group == "synthetic"]
    lines += ["## Today's figures", ""]
    lines += ["Real photos against a TSDF mesh fused from the other frames of the same sequence "
              "(every 5th frame held out as a query; *split* sets: mesh from the first half of the trajectory, "
              "queries from the second half, where no mapping camera stood), and synthetic scenes with exact "
              "ground truth. "
              "Query sets start at an exact offset from the truth without prior covariance; bags run "
              "the node's tracker (`mcloc refine-bag`: standalone for the first frame and relocalizations, "
              "then tracking) and are scored by `mcloc evaluate`.", ""]
    if real:
        lines += ["**Real scenes**", ""] + table(real) + [""]
    if synth:
        lines += ["**Synthetic scenes**", ""] + table(synth) + [""]
    lines += ["A failure is an error above 10 cm or 5 deg; *flagged* failures are reported not converged "
              "(a node does not publish them). *Inside 95 %*: converged results (bags: published frames with a "
              "covariance) whose truth lies inside the 95 % ellipsoid of their 6-dof covariance.", ""]
    if draw:
        plots.mkdir(parents=True, exist_ok=True)
        plot_accuracy(rows, plots / "accuracy.png")
        plot_speed(rows, plots / "speed.png")
        has_cal = plot_calibration(out, plots / "calibration.png")
    else:
        has_cal = (plots / "calibration.png").is_file()
    lines += ["![error CDFs per set](" + f"{rel}/accuracy.png)", "",
              "## Calibration", ""]
    conv = [r for r in rows if r.inside_of]
    if conv:
        ins, tot = sum(r.inside for r in conv), sum(r.inside_of for r in conv)
        lines += [f"Pooled over the sets, {ins} of {tot} converged (published) results lie inside their 95 % "
                  f"ellipsoid ({100 * ins / tot:.1f} %; a calibrated covariance holds 95 %)."]
        d2 = ", ".join(f"{r.key} {num(r.median_d2, '.2f')}" for r in conv)
        lines += [f"Median Mahalanobis distance^2 of those results, per set (a calibrated 6-dof covariance: "
                  f"5.35; below it the covariance is wider than the errors): {d2}.", ""]
    if has_cal:
        lines += ["Each query's error against the 2-sigma its covariance reports along the error's direction "
                  "(crosses: flagged not converged; `bench_truth.py --replot`):", "",
                  f"![error against reported 2-sigma]({rel}/calibration.png)", ""]
    lines += ["## Speed", "",
              "| set | preset | median s / query | slowest s / query |", "|---|---|---|---|"]
    for r in rows:
        slow = max_seconds(out, r)
        lines.append(f"| `{r.key}` | {r.preset} | {num(r.seconds, '.2f')} | {num(slow, '.2f')} |")
    lines += ["", "CPU figures unless the machine line above names a GPU; one job at a time.", "",
              f"![time against error]({rel}/speed.png)", ""]
    lines += soak_lines(out)
    lines += regenerate_lines()
    made = sorted({c for r in rows for c in r.meta.get("made", [])})
    works = sorted({r.meta["work"] for r in rows if "work" in r.meta})
    if works:
        lines += [f"This run's work folder: {', '.join(f'`{w}`' for w in works)}. "
                  + ("It made: " + "; ".join(f"`{c}`" for c in made) + ". The rest was found there, made earlier."
                     if made else "Everything the sets read was found there, made earlier (possibly with other "
                     "options than those above)."), ""]
    page.write_text(wrap(lines))


def wrap(lines: list[str], width: int = 100) -> str:
    """The page's text: prose wrapped at ``width``; tables, headings, images, code and list items
    as they are (list items wrapped with a hanging indent)."""
    out = []
    for line in lines:
        if len(line) <= width or line.startswith(("|", "#", "!", "    ", "**(")):
            out.append(line)
        elif line.startswith("- "):
            out += textwrap.wrap(line, width, subsequent_indent="  ", break_on_hyphens=False, break_long_words=False)
        else:
            out += textwrap.wrap(line, width, break_on_hyphens=False, break_long_words=False)
    return "\n".join(out)


def max_seconds(out: Path, r: Row) -> float:
    f = out / f"{r.key}.json"
    if f.is_file():
        rows = json.loads(f.read_text())["sets"][r.key]["rows"]
        return float(max(x["seconds"] for x in rows))
    f = out / r.key / "results.json"
    if f.is_file():
        s = [x["seconds"] for x in json.loads(f.read_text())["frames"] if x.get("steps")]
        return float(max(s)) if s else math.nan
    return math.nan


def soak_lines(out: Path) -> list[str]:
    """The soaks' section: one row per soak run found in ``out``."""
    rows, once = [], []
    for k in SOAK_SETS:
        f = out / k.key / "soak.json"
        if not f.is_file():
            continue
        sm, meta = json.loads(f.read_text())["summary"], read_meta(out, k.key)
        if "--once" in k.args:
            once += heldout_lines(k, sm, meta)
            continue
        rows.append(
            f"| {k.label} | {sm.get('minutes', float('nan')):.0f} | {sm.get('first_pose_after_s') or float('nan'):.0f} s "
            f"| {pct(sm.get('tracking_share_after_first_relocalization', float('nan')))} "
            f"({pct(sm.get('tracking_share_without_requested_relocalizations', float('nan')))}) "
            f"| {sm.get('poses_per_s_after_first_pose', float('nan')):.2f} "
            f"| {num(100 * sm.get('pose_true_error_median_m', float('nan')), '.1f')} cm / "
            f"{num(sm.get('pose_true_error_median_deg', float('nan')), '.2f')} deg "
            f"| {sm.get('failures_n', 0)} ({sm.get('failures_of_good_frames', 0)}) "
            f"| {num(sm.get('rss_after_refinement_growth_after_minute_1_pct', float('nan')), '+.1f')} % / "
            f"{num(sm.get('rss_growth_after_minute_1_pct', float('nan')), '+.1f')} % "
            f"| {1000 * sm.get('service_answer_median_s', float('nan')):.0f} / "
            f"{1000 * sm.get('service_answer_max_s', float('nan')):.0f} ms | {meta.get('commit', '?')}, "
            f"{meta.get('date', '?')}, load {meta.get('load_1min', float('nan')):.1f} |")
    if not rows:
        return once
    return ["## Staying on track (10-minute soaks)", "",
            "The real node over DDS, fed images, camera_info and odometry for ten minutes from its first pose "
            "(`scripts/soak.py --after-first-pose`); `~/relocalize` is called every 3 minutes. *Tracking*: share of "
            "/diagnostics samples in the tracking state (in brackets: without the soak's own relocalize requests). "
            "*Failures*: frames refined and not published (in brackets: those whose refused pose was within "
            "5 cm / 2 deg of the truth). *RSS*: the node's growth after the first minute, right after a "
            "refinement (heap trimmed: its live memory) / at the minute marks.", "",
            "| soak | min | first pose | tracking | poses/s | true error, median | failures | RSS after min 1 "
            "| services median / max | commit, date, load at start |", "|" + "---|" * 10, *rows, "", *once]


def heldout_lines(k: SoakSet, sm: dict, meta: dict) -> list[str]:
    """A bag played once into the node: the share of its images that got a pose."""
    n, got = sm.get("images_sent_in_all", 0), sm.get("images_with_a_pose", 0)
    first = sm.get("first_pose_after_s") or float("nan")
    return [f"**Every frame at a slow rate.** {k.label} (`scripts/soak.py --mode {k.mode} {' '.join(a.format(work='W') for a in k.args)}`): "
            f"**{got} of {n} images got a pose** ({pct(got / n if n else float('nan'))}); the first {first:.0f} s "
            f"after the player started (the first relocalization; the frames meanwhile waited in the node's queue, "
            f"latest pose {sm.get('latency_max_s', float('nan')):.0f} s after its image); true error median "
            f"{num(100 * sm.get('pose_true_error_median_m', float('nan')), '.1f')} cm / "
            f"{num(sm.get('pose_true_error_median_deg', float('nan')), '.2f')} deg; {sm.get('failures_n', 0)} "
            f"failures. At {meta.get('commit', '?')}, {meta.get('date', '?')}, load "
            f"{meta.get('load_1min', float('nan')):.1f}.", ""]


def regenerate_lines() -> list[str]:
    q03, q01 = shlex.join(Q03_ARGS), shlex.join(Q01_ARGS)
    return ["## How these figures are made", "",
            "One command makes what is missing, runs every set and writes this page and its plots:", "",
            "    python benchmarks/results.py [--n N] [--work runs/results_work]", "",
            "Rows, logs and stamps land in `runs/results/` (ignored by git); `--only-render` writes the page "
            "again from them. What it runs, per scene:", "",
            "- meshes: `mcloc mesh-from-rgbd --frames ../shared/data/<scene> --out W/<scene>/mesh.ply "
            "--exclude-every 5` (SUN3D: fragment 2; 2 cm voxels);",
            f"- queries: `mcloc make-queries --mesh-info W/<scene>/mesh.ply.json --out W/<scene>/q03 {q03}` "
            f"and `... --out W/<scene>/q01 {q01} --bag-prior-every 7|4` (SUN3D, TUM; no odometry); TUM's "
            "`q01_vga` (the held-out soak's bag) adds `--bag-odom-drift 1 --width 640 --height 480`;",
            f"- retrieval-like starts: `... --out W/<scene>/near {shlex.join(NEAR_ARGS)}` (each query starts at "
            "the true pose of its nearest mapping frame);",
            "- split: `mcloc mesh-from-rgbd ... --out W/<scene>_split/mesh.ply --use 0:25|0:94`, the same three "
            "query sets with `--use 25:50:2|94:188:8` (q01 and its bag: `--use 25:50|94:188`); SUN3D's `q03_map` "
            "adds `--truth map`;",
            "- synthetic: `mcloc make-scene --kind street|room --out W/<kind>` (20 queries from 1.5 m / 10 deg), "
            f"`mcloc make-bag --scene W/street --out W/bag --frames {STREET_BAG_FRAMES}`;",
            "- a query set: `python benchmarks/bench_truth.py --set KEY:MESH:QUERIES --preset P [--n N] "
            "--json runs/results/KEY.json --plot runs/results/KEY.png`;",
            "- a bag: `mcloc refine-bag --mesh M --bag B --out runs/results/KEY --up-axis U`, then "
            "`mcloc evaluate --gt B --est runs/results/KEY/poses.tum --results runs/results/KEY/results.json "
            "--out runs/results/KEY/eval`;",
            "- a soak: `python scripts/soak.py --mode street|bag ... --out runs/results/KEY` (its arguments are "
            "in the soak's row).", "",
            "Why the presets are as they are: [DECISIONS.md](DECISIONS.md). The lab notebook these choices came "
            "from (3,355 lines, issues 2-9) is in git: `git show b37583d:docs/RESULTS.md`.", ""]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "results_work",
                   help="scenes, meshes, query sets and bags (made where missing)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "results", help="raw rows (default runs/results)")
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data",
                   help="the RGB-D sequences (sun3d_studyroom/, tum_fr3_teddy/)")
    p.add_argument("--n", type=int, default=None, help="first N queries (frames of a bag) of each set; default all")
    p.add_argument("--sets", default=",".join(ALL_KEYS), help=f"comma-separated, of: {', '.join(ALL_KEYS)}")
    p.add_argument("--only-render", action="store_true", help="no runs: the page again from --out's rows")
    p.add_argument("--page", type=Path, default=ROOT / "docs" / "RESULTS.md")
    p.add_argument("--plots", type=Path, default=ROOT / "docs" / "results")
    args = p.parse_args()
    keys = [k.strip() for k in args.sets.split(",") if k.strip()]
    unknown = sorted(set(keys) - set(ALL_KEYS))
    if unknown:
        p.error(f"unknown sets {unknown}; choose from {', '.join(ALL_KEYS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.only_render:
        command = "python benchmarks/results.py " + shlex.join(sys.argv[1:])
        work = args.work.resolve()
        made = []
        for path, cmd in make_steps(work, args.data.resolve()):
            if not path.exists() and needed(set(keys), path, work):
                run(cmd, args.out / "results.log")
                made.append(shlex.join(cmd))
        run_sets(keys, work, args.out, args.n, command.strip(), made)
    render(args.out, args.page, args.plots)
    print(f"wrote {args.page}")


if __name__ == "__main__":
    main()
