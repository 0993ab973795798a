"""Forward+backward time and peak memory of each uncertainty head with its loss.

Run from the repository root (about 1.5 minutes per round on a loaded 2-core machine)::

    .venv/bin/python benchmarks/bench_heads.py --rounds 5 --out benchmarks/RESULTS_heads.md

Each case runs in its own subprocess: ``make_head(kind, 1024)`` (mean regressed, Table 1's
layout) + :class:`handuq.losses.UncertaintyLoss` + ``backward()`` on a batch of 64, for
out-dim 63 (21 joints) and 2334 (778 vertices), N in {1, 25} and MC vs closed-form MSE.
Time is the CPU time (``time.process_time``) of one step on one thread, which other processes'
load on a shared machine does not inflate the way it inflates wall-clock time: the median of
``--repeats`` timed steps after ``--warmup`` untimed ones, and the minimum of that over
``--rounds`` fresh processes; the rounds run all cases in turn, so that a burst of load on the
machine affects every case rather than one. Peak memory is the growth of the process's peak
resident set (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) from just before the first
forward to after the last backward: it counts activations, gradients and workspace of one
step (parameters and inputs are allocated before the baseline), and it is why every case
needs a fresh process. The Full head at out-dim 2334 is not run (2.8 G parameters, 11 GB in
float32); its needs are computed instead.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from handuq.fileio import atomic_open
from handuq.heads import make_head, parameter_count
from handuq.losses import UncertaintyLoss
from handuq.topology import OUT_DIM, VERTEX_OUT_DIM

BATCH = 64
IN_FEATURES = 1024
GIB = 1024**3


@dataclass(frozen=True)
class Case:
    kind: str
    out_dim: int
    num_samples: int
    mse: str

    @property
    def label(self) -> str:
        if self.kind.startswith("ours"):
            return f"{self.kind} N={self.num_samples} {self.mse}"
        return self.kind


def cases() -> list[Case]:
    """Every measured case; N and the MSE mode only matter for ours / ours_wo_linear."""
    out = []
    for out_dim in (OUT_DIM, VERTEX_OUT_DIM):
        for kind in ("deterministic", "diagonal", "full"):
            if kind == "full" and out_dim == VERTEX_OUT_DIM:
                continue
            out.append(Case(kind, out_dim, 1, "mc"))
        for kind in ("ours", "ours_wo_linear"):
            for num_samples in (1, 25):
                for mse in ("mc", "closed_form"):
                    out.append(Case(kind, out_dim, num_samples, mse))
    return out


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def run_case(case: Case, warmup: int, repeats: int) -> dict:
    """Time and measure one case in this process."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    head = make_head(case.kind, IN_FEATURES, num_samples=case.num_samples, out_dim=case.out_dim)
    loss_fn = UncertaintyLoss(mse=case.mse)
    features = torch.randn(BATCH, IN_FEATURES)
    target = 0.01 * torch.randn(BATCH, case.out_dim // 3, 3)
    generator = torch.Generator().manual_seed(0)

    def step() -> None:
        mean, dist = head(features)
        total = (mean - target).abs().sum() + loss_fn(dist, target, generator=generator)["loss"]
        total.backward()
        head.zero_grad(set_to_none=False)

    baseline = _peak_rss_bytes()
    times = []
    for i in range(warmup + repeats):
        start = time.process_time()
        step()
        if i >= warmup:
            times.append(time.process_time() - start)
    return {
        **asdict(case),
        "params": parameter_count(head.parameters()),
        "time_ms": 1e3 * statistics.median(times),
        "peak_mib": (_peak_rss_bytes() - baseline) / 2**20,
    }


def full_head_needs(out_dim: int, batch: int = BATCH, in_features: int = IN_FEATURES) -> dict:
    """What the Full head needs in float32 at ``out_dim``, computed, not run."""
    outputs = out_dim + out_dim * (out_dim + 1) // 2  # mean + precision Cholesky entries
    params = (in_features + 1) * outputs
    weights = 4 * params
    activations = 4 * batch * (outputs + 2 * out_dim * out_dim)  # readout, L, its gradient
    forward = 4 * batch * (outputs + out_dim * out_dim)  # readout and L, no gradients
    return {
        "out_dim": out_dim,
        "params": params,
        "weights_gib": weights / GIB,
        "train_gib": (4 * weights + activations) / GIB,  # weights, grads, 2 AdamW moments
        "activations_gib": activations / GIB,
        "inference_gib": (weights + forward) / GIB,
    }


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}; torch {torch.__version__}; 1 thread; Python {platform.python_version()}"


def format_results(rows: list[dict], command: str) -> str:
    lines = [
        "# Uncertainty heads: forward+backward cost",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {_machine()} (CPU only, shared by other jobs).",
        "",
        f"Batch {BATCH}, in_features {IN_FEATURES}, mean regressed by the head (Table 1's layout),",
        "loss = L1 on the mean (stand-in for L_DETER) + UncertaintyLoss (paper NLL, given MSE).",
        "Time: CPU time of one step on one thread (process_time; wall clock on this shared",
        "machine varied 2x between identical cases), median of the timed steps, best of the",
        "rounds. Peak: growth of the peak RSS",
        "during the steps (activations, gradients, workspace; median of the rounds), one",
        "fresh process per case and round. Ratios are to Diagonal at the same out-dim,",
        "measured in the same run.",
        "",
    ]
    for out_dim in (OUT_DIM, VERTEX_OUT_DIM):
        subset = [r for r in rows if r["out_dim"] == out_dim]
        diag = next(r for r in subset if r["kind"] == "diagonal")
        lines += [
            f"## out-dim {out_dim}",
            "",
            "| head | params | time (ms) | x Diagonal | peak (MiB) | x Diagonal |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in subset:
            label = Case(r["kind"], r["out_dim"], r["num_samples"], r["mse"]).label
            lines.append(
                f"| {label} | {r['params']:,} | {r['time_ms']:.2f} |"
                f" {r['time_ms'] / diag['time_ms']:.2f} | {r['peak_mib']:.1f} |"
                f" {r['peak_mib'] / max(diag['peak_mib'], 1e-9):.2f} |"
            )
        lines.append("")
    for out_dim in (OUT_DIM, VERTEX_OUT_DIM):
        need = full_head_needs(out_dim)
        lines.append(
            f"Full head at out-dim {out_dim} (computed, float32): {need['params']:,} parameters,"
            f" {need['weights_gib']:.3g} GiB of weights. Training with AdamW (weights, gradients,"
            f" 2 moments, activations at batch {BATCH}): {need['train_gib']:.3g} GiB, fits in"
            f" 24 GB: {'yes' if need['train_gib'] * GIB < 24e9 else 'no'}. Inference (weights,"
            f" readout, L): {need['inference_gib']:.3g} GiB, fits in 24 GB:"
            f" {'yes' if need['inference_gib'] * GIB < 24e9 else 'no'}."
        )
        lines.append("")
    small = {
        r["kind"] + r["mse"] + str(r["num_samples"]): r for r in rows if r["out_dim"] == OUT_DIM
    }
    diag_ms = small["diagonalmc1"]["time_ms"]
    mc, closed = small["oursmc25"]["time_ms"], small["oursclosed_form25"]["time_ms"]
    lines.append(
        f"Target (ours <= 1.2x Diagonal at out-dim {OUT_DIM}): the paper's default, N=25 MC,"
        f" costs {mc / diag_ms:.2f}x ({'met' if mc <= 1.2 * diag_ms else 'not met'}); the"
        f" closed-form MSE costs {closed / diag_ms:.2f}x"
        f" ({'met' if closed <= 1.2 * diag_ms else 'not met'})."
    )
    lines.append("")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3, help="fresh processes per case")
    parser.add_argument("--case", type=str, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case is not None:  # child process: one case, JSON on stdout
        print(json.dumps(run_case(Case(**json.loads(args.case)), args.warmup, args.repeats)))
        return 0
    runs: dict[Case, list[dict]] = {case: [] for case in cases()}
    for round_index in range(args.rounds):  # rounds interleave the cases: load hits all alike
        for case in runs:
            child = [sys.executable, __file__, "--case", json.dumps(asdict(case))]
            child += ["--warmup", str(args.warmup), "--repeats", str(args.repeats)]
            result = subprocess.run(child, capture_output=True, text=True, check=True)
            runs[case].append(json.loads(result.stdout.strip().splitlines()[-1]))
            print(f"round {round_index} {case.out_dim:5d} {case.label:32s}"
                  f" {runs[case][-1]['time_ms']:9.2f} ms", flush=True)  # fmt: skip
    rows = []
    for case_runs in runs.values():
        row = dict(case_runs[0])
        row["time_ms"] = min(r["time_ms"] for r in case_runs)  # least disturbed by other load
        row["peak_mib"] = statistics.median(r["peak_mib"] for r in case_runs)
        rows.append(row)
    command = "python benchmarks/bench_heads.py " + " ".join(sys.argv[1:])
    text = format_results(rows, command.strip())
    print(text)
    if args.out is not None:
        with atomic_open(args.out) as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
