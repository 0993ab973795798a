"""Benchmark of the evaluation toolkit against a per-sample loop written from the protocols.

1. The full metric set on FreiHAND's evaluation size (3,960 hands, 21 joints, 778 vertices,
   full 63 x 63 covariances) on arrays in memory: ``handuq.evaluation.evaluate`` against the
   FreiHAND/release-style loop (one sample at a time: scipy Procrustes, per-point lists, a k-d
   tree per sample for the F-scores as the official open3d call, the release's sparsification
   loop, one Cholesky per hand).
2. The whole ``handuq evaluate`` command on challenge-size JSON files against a per-sample
   script (``json.load`` + the same loop) reading the same files.

Hands come from the procedural MANO hand (``handuq.hand.HandLayer``). Files go to a temporary
folder (``--workdir``, default under /tmp) and are deleted afterwards.

    .venv/bin/python benchmarks/bench_evaluation.py [--part memory|files|parse|both] [--repeats K]

handuq and the baseline run alternately (pairs); every row carries the 1-minute load average
before and after it (the machine is shared). ``--part parse`` times the JSON reading alone.
``--part memory`` also times handuq's first call in fresh processes: with an empty numba cache
(the kernels compile) and again with that cache filled; the pairs after it are warm.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.integrate import simpson
from scipy.linalg import orthogonal_procrustes
from scipy.spatial import cKDTree

from handuq.evaluation.calibration import joint_blocks

N_HANDS = 3960
PERCENT = list(range(2, 101, 2))
LEVELS = (0.5, 0.68, 0.9, 0.95, 0.99)


def make_data(n: int = N_HANDS, seed: int = 0):
    """Ground truth and predictions (metres) from the procedural hand, and full covariances."""
    import torch

    from handuq.hand import HandLayer

    torch.manual_seed(seed)
    layer = HandLayer()
    orient = torch.randn(n, 3) * 0.8
    pose = torch.randn(n, 45) * 0.3
    betas = torch.randn(n, 10) * 0.5
    transl = torch.randn(n, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.6])
    with torch.no_grad():
        gt = layer.forward_axis_angle(orient, pose, betas, transl)
        noise = 0.05 + 0.1 * torch.rand(n, 1)  # per-hand difficulty
        pred = layer.forward_axis_angle(
            orient + torch.randn(n, 3) * 0.05,
            pose + torch.randn(n, 45) * noise,
            betas + torch.randn(n, 10) * 0.2,
            transl + torch.randn(n, 3) * 0.01,
        )
    rng = np.random.default_rng(seed)
    factor = rng.normal(size=(n, 63, 63)) / np.sqrt(63)
    scale = (noise.numpy()[:, :, None] * 1e-2) ** 2
    cov = (factor @ np.swapaxes(factor, 1, 2) + 0.3 * np.eye(63)) * scale
    return (
        gt.joints_m.double().numpy(),
        gt.vertices_m.double().numpy(),
        pred.joints_m.double().numpy(),
        pred.vertices_m.double().numpy(),
        cov,
    )


# ---- the per-sample loop, written from PROTOCOLS.md -------------------------------------


def _align_one(gt, pred):
    t1, t2 = gt.mean(0), pred.mean(0)
    g, p = gt - t1, pred - t2
    s1, s2 = np.linalg.norm(g) + 1e-8, np.linalg.norm(p) + 1e-8
    rotation, s = orthogonal_procrustes(g / s1, p / s2)
    return np.dot(p / s2, rotation.T) * s * s1 + t1


def _fscore_one(gt, pred, threshold):
    d_gt, _ = cKDTree(pred).query(gt)
    d_pred, _ = cKDTree(gt).query(pred)
    precision, recall = np.mean(d_gt < threshold), np.mean(d_pred < threshold)
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def _auc(lists):
    thresholds = np.linspace(0.0, 0.05, 100)
    norm = np.trapezoid(np.ones_like(thresholds), thresholds)
    out = []
    for data in lists:
        data = np.array(data)
        out.append(np.trapezoid([np.mean(data <= t) for t in thresholds], thresholds) / norm)
    return float(np.mean(out))


def loop_metrics(gt_j, gt_v, pred_j, pred_v, unc, cov, bootstrap: int = 0, seed: int = 0):
    """One sample at a time; ``cov`` may be None (scalar uncertainty only)."""
    root, pa_j = [[] for _ in range(21)], [[] for _ in range(21)]
    pa_v = [[] for _ in range(778)]
    f5, f15, nll, covered = [], [], [], {level: [] for level in LEVELS}
    quantiles = {level: stats.chi2.ppf(level, 3) for level in LEVELS}
    for i in range(len(gt_j)):
        gj, gv, pj, pv = (np.asarray(a[i], dtype=np.float64) for a in (gt_j, gt_v, pred_j, pred_v))
        aj, av = _align_one(gj, pj), _align_one(gv, pv)
        rel = (pj - pj[0]) - (gj - gj[0])
        # as FreiHAND's EvalUtil.feed: distances of one sample at once, appended per point
        d_root, d_j = np.sqrt((rel**2).sum(1)), np.sqrt(((aj - gj) ** 2).sum(1))
        d_v = np.sqrt(((av - gv) ** 2).sum(1))
        for k in range(21):
            root[k].append(d_root[k])
            pa_j[k].append(d_j[k])
        for k in range(778):
            pa_v[k].append(d_v[k])
        f5.append(_fscore_one(gv, av, 0.005))
        f15.append(_fscore_one(gv, av, 0.015))
        if cov is not None:
            # root-relative residuals r_j - r_0 = A r have covariance A C A^T
            a = np.eye(63)
            a[:, :3] -= np.tile(np.eye(3), (21, 1))
            rel_cov = a @ cov[i] @ a.T
            r = rel[1:].reshape(-1) * 1000
            c = rel_cov[3:, 3:] * 1e6
            chol = np.linalg.cholesky(c)
            z = np.linalg.solve(chol, r)
            nll.append(0.5 * (z @ z + 2 * np.log(np.diag(chol)).sum() + 60 * np.log(2 * np.pi)))
            for k in range(1, 21):
                block = rel_cov[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] * 1e6
                m2 = rel[k] * 1000 @ np.linalg.solve(block, rel[k] * 1000)
                for level in LEVELS:
                    covered[level].append(m2 <= quantiles[level])
    out = {
        "mpjpe_mm": float(np.mean([np.mean(e) for e in root])) * 1000,
        "pa_mpjpe_mm": float(np.mean([np.mean(e) for e in pa_j])) * 1000,
        "auc_j": _auc(pa_j),
        "pa_mpvpe_mm": float(np.mean([np.mean(e) for e in pa_v])) * 1000,
        "auc_v": _auc(pa_v),
        "f_at_5mm": float(np.mean(f5)),
        "f_at_15mm": float(np.mean(f15)),
    }
    errors = np.array(root) * 1000  # (21, N): joint-major pooling
    unc_t = np.asarray(unc, dtype=np.float64).T
    out.update(_sorting(errors, unc_t))
    if cov is not None:
        out["nll"] = float(np.mean(nll))
        out["coverage"] = {f"{level:g}": float(np.mean(v)) for level, v in covered.items()}
    if bootstrap:
        rng = np.random.default_rng(seed)
        values = []
        for _ in range(bootstrap):
            idx = rng.integers(0, errors.shape[1], errors.shape[1])
            values.append(_sorting(errors[:, idx], unc_t[:, idx])["ause"])
        out["ci_ause"] = list(np.percentile(values, [2.5, 97.5]))
    return out


def _sorting(errors, unc_t):
    e, u = errors.reshape(-1), unc_t.reshape(-1)
    by_unc, by_err = e[np.argsort(u, kind="stable")], e[np.argsort(e, kind="stable")]
    curve, diff = [], []
    for x in PERCENT:
        k = int(len(e) * (x / 100))
        curve.append(by_unc[:k].mean())
        diff.append(by_unc[:k].mean() - by_err[:k].mean())
    e_wo, u_wo = errors[1:].reshape(-1), unc_t[1:].reshape(-1)
    return {
        "ausc": float(simpson(curve, x=PERCENT)),
        "ause": float(simpson(diff, x=PERCENT)),
        "pearson": float(stats.pearsonr(e_wo, u_wo).statistic),
        "spearman": float(stats.spearmanr(e_wo, u_wo).statistic),
    }


# ---- part 1: arrays in memory ------------------------------------------------------------


def _load() -> float:
    """The 1-minute load average now (what ``uptime`` prints first)."""
    return os.getloadavg()[0]


def _max_rel_diff(fast: dict, slow: dict) -> float:
    return max(
        abs(fast[k] - slow[k]) / max(abs(slow[k]), 1e-300)
        for k in slow
        if not isinstance(slow[k], (dict, list))
    )


# run in a fresh process: import time and first ``evaluate`` on 8 random hands, as JSON
_FIRST_CALL = """
import json, time
start = time.perf_counter()
import numpy as np
from handuq.evaluation import evaluate
imported = time.perf_counter()
rng = np.random.default_rng(0)
gt_v = rng.normal(size=(8, 778, 3)) * 0.05
gt_j = gt_v[:, :21]
cov = np.eye(63) * 1e-5 + np.zeros((8, 1, 1))
evaluate(gt_j, gt_v, gt_j + 1e-3, gt_v + 1e-3, cov, bootstrap=0)
print(json.dumps({"import": imported - start, "first": time.perf_counter() - imported}))
"""


def _row(cells: list[str], load_before: float) -> str:
    """One table row, the load average before and now appended; printed as it comes."""
    row = "| " + " | ".join([*cells, f"{load_before:.1f} -> {_load():.1f}"]) + " |"
    print(row, flush=True)
    return row


def first_call_rows() -> list[str]:
    """handuq's cold start in two fresh processes sharing a new numba cache folder: the first
    compiles every kernel, the second loads them from that cache."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="handuq_numba_") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("empty numba cache (compiles)", "numba cache filled"):
            load_before = _load()
            out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, check=True,
                                 capture_output=True, text=True).stdout  # fmt: skip
            times = json.loads(out.strip().splitlines()[-1])
            first = f"{times['first']:.2f} s (import {times['import']:.2f} s)"
            run = f"first call in a fresh process (8 hands), {label}"
            rows.append(_row([run, first, "-", "-", "-"], load_before))
    return rows


def bench_memory(repeats: int) -> list[str]:
    """handuq and the loop alternate (handuq, loop, handuq, loop, ...): each pair ran at about
    the same load, so the per-pair ratio is the fair number. The pairs are warm (the numba
    kernels loaded by a first call on 8 hands); :func:`first_call_rows` times the cold start."""
    from handuq.evaluation import evaluate

    rows = first_call_rows()
    gt_j, gt_v, pred_j, pred_v, cov = make_data()
    unc = np.trace(joint_blocks(cov), axis1=-2, axis2=-1)
    evaluate(gt_j[:8], gt_v[:8], pred_j[:8], pred_v[:8], cov[:8], bootstrap=0)  # warm-up
    for label, bootstrap in (("without ci", 0), ("with ci (200 bootstrap replicates)", 200)):
        for run in range(repeats):
            load_before = _load()
            start = time.perf_counter()
            fast = evaluate(gt_j, gt_v, pred_j, pred_v, cov, bootstrap=bootstrap)
            t_fast = time.perf_counter() - start
            start = time.perf_counter()
            slow = loop_metrics(gt_j, gt_v, pred_j, pred_v, unc, cov, bootstrap=bootstrap)
            t_slow = time.perf_counter() - start
            cells = [f"full metric set, {label}, pair {run + 1}", f"{t_fast:.2f} s",
                     f"{t_slow:.2f} s", f"{t_slow / t_fast:.1f}x",
                     f"{_max_rel_diff(fast, slow):.1e}"]  # fmt: skip
            rows.append(_row(cells, load_before))
    return rows


# ---- part 2: files ------------------------------------------------------------------------


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj))


def write_files(folder: Path) -> dict[str, Path]:
    gt_j, gt_v, pred_j, pred_v, cov = make_data()
    unc = np.trace(joint_blocks(cov), axis1=-2, axis2=-1)
    (folder / "gt").mkdir(parents=True)
    _dump(folder / "gt" / "evaluation_xyz.json", gt_j.tolist())
    _dump(folder / "gt" / "evaluation_verts.json", gt_v.tolist())
    _dump(folder / "pred.json", [pred_j.tolist(), pred_v.tolist()])
    _dump(folder / "uncertainty.json", [unc.tolist()])
    return {"gt": folder / "gt", "pred": folder / "pred.json", "unc": folder / "uncertainty.json"}


def per_sample_script(gt: Path, pred: Path, unc: Path, out: Path) -> None:
    """The baseline: the standard library's json, then the per-sample loop."""
    with open(gt / "evaluation_xyz.json") as handle:
        gt_j = json.load(handle)
    with open(gt / "evaluation_verts.json") as handle:
        gt_v = json.load(handle)
    with open(pred) as handle:
        pred_j, pred_v = json.load(handle)
    with open(unc) as handle:
        uncertainty = json.load(handle)[0]
    metrics = loop_metrics(gt_j, gt_v, pred_j, pred_v, uncertainty, None)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))


def _timed(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def bench_files(workdir: Path, repeats: int) -> list[str]:
    """``handuq evaluate`` and the per-sample script alternate, ``repeats`` pairs."""
    files = write_files(workdir)
    size = sum(p.stat().st_size for p in workdir.rglob("*.json")) / 1e6
    handuq = str(Path(sys.executable).with_name("handuq"))
    ours = [handuq, "evaluate", "--gt", str(files["gt"]), "--pred", str(files["pred"]),
            "--uncertainty", str(files["unc"]), "--out", str(workdir / "out")]  # fmt: skip
    baseline = [sys.executable, __file__, "--baseline", str(files["gt"]), str(files["pred"]),
                str(files["unc"]), str(workdir / "out_loop")]  # fmt: skip
    rows = []
    for run in range(repeats):
        load_before = _load()
        t_ours = _timed(ours)
        t_base = _timed(baseline)
        a = json.loads((workdir / "out" / "metrics.json").read_text())
        b = json.loads((workdir / "out_loop" / "metrics.json").read_text())
        worst = max(abs(a[k] - b[k]) / abs(b[k]) for k in b)
        rows.append(
            f"| `handuq evaluate` on {size:.0f} MB of JSON, pair {run + 1} | {t_ours:.2f} s "
            f"| {t_base:.2f} s | {t_base / t_ours:.1f}x | {worst:.1e} "
            f"| {load_before:.1f} -> {_load():.1f} |"
        )
        print(rows[-1], flush=True)
    return rows


def bench_parse(workdir: Path, repeats: int) -> list[str]:
    """Reading the same files: ``load_inputs`` in-process and in two worker processes, against
    the baseline's ``json.load`` of the same files; alternating."""
    from handuq.evaluation.io import load_inputs

    files = write_files(workdir)
    names = [files["gt"] / "evaluation_xyz.json", files["gt"] / "evaluation_verts.json"]
    names.append(files["pred"])

    def stdlib() -> None:
        for name in names:
            with open(name) as handle:
                json.load(handle)

    runs = {
        "handuq load_inputs, in-process": lambda: load_inputs(
            files["gt"], [files["pred"]], processes=1
        ),  # fmt: skip
        "handuq load_inputs, 2 worker processes": lambda: load_inputs(
            files["gt"], [files["pred"]], processes=2
        ),
        "json.load (the per-sample script)": stdlib,
    }
    rows = []
    for run in range(repeats):
        for label, call in runs.items():
            load_before = _load()
            start = time.perf_counter()
            call()
            elapsed = time.perf_counter() - start
            rows.append(f"| {label}, round {run + 1} | {elapsed:.2f} s "
                        f"| {load_before:.1f} -> {_load():.1f} |")  # fmt: skip
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("memory", "files", "parse", "both"), default="both")
    parser.add_argument("--repeats", type=int, default=2, help="pairs (handuq, baseline) per run")
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--baseline", nargs=4, type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.baseline:
        per_sample_script(*args.baseline)
        return
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.processor()}")
    if args.part == "parse":
        print("| run | time | load average before -> after |")
        print("|---|---|---|")
    else:
        print("| run | handuq | per-sample loop | speed-up | max rel. diff | load average |")
        print("|---|---|---|---|---|---|")
    if args.part in ("memory", "both"):
        bench_memory(args.repeats)
    if args.part in ("files", "parse", "both"):
        workdir = Path(tempfile.mkdtemp(prefix="handuq_bench_", dir=args.workdir))
        try:
            if args.part == "parse":
                bench_parse(workdir, args.repeats)
            else:
                bench_files(workdir, args.repeats)
        finally:
            shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
