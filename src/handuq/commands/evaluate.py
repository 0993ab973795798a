"""``handuq evaluate``: pose and uncertainty metrics, calibration, report and figures.

Examples::

    handuq evaluate --dataset freihand --gt freihand/ --pred pred.json \\
        --uncertainty cov.npz --out eval/
    handuq evaluate --dataset ho3d --gt ho3d_gt/ --pred ours=ours.json diag=diag.json \\
        --uncertainty ours=ours.npz diag=diag_unc.json --recalibrate-fraction 0.5 --out eval/
    handuq evaluate --dataset sequences --gt data/video --pred tracks/ --split evaluation \\
        --out eval_tracks/

Writes ``OUT/metrics.json`` (last, atomically: a failed or stopped run leaves none),
``OUT/report.md`` and PNG figures; an output folder that cannot be written is refused before
anything is computed, and so is a metric that comes out NaN or infinite (undefined for the
inputs, a constant uncertainty say): nothing is written then. An ``.npz`` uncertainty must
record the SHA-256 of its prediction file (``pred_sha256``, written by ``handuq infer``) and
match the ``--pred`` file it is given; ``--unpaired`` accepts an archive without the entry
(another tool's), unchecked, with a note on stderr.
With several ``--pred NAME=FILE``, ``metrics.json`` maps each name to its metrics.
``--recalibrate-fraction F`` splits the hands at random (``--seed``) into a calibration share
``F``, on which a covariance scale is fitted by maximum likelihood, and a test share on which
the metrics are reported before and after (key ``recalibration``). ``--map NAME=FILE`` adds a
linear map of the joints (``(M, 63)`` rows, ``--map-group`` rows per quantity) to the
cross-joint metrics of every method with a distribution (key ``correlation``), e.g.
``--map palm=palm.csv``.

``--dataset sequences`` scores hands tracked through synthetic videos (``handuq track``'s
``TRACKS/{name}.jsonl`` against ``SEQ_ROOT/{split}/{name}.npz``, every video of ``--split``;
:func:`handuq.evaluation.tracks.evaluate_tracks`) and writes ``OUT/metrics.json`` (last) and
``OUT/report.md``; a video whose lines stop early (a stopped run) is scored on its frames, with
a note on stderr. The options of the single-image datasets do not apply there.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Iterator
from pathlib import Path

from tqdm import tqdm

from handuq.commands.arguments import add_choice, add_flag
from handuq.errors import HandUQError, InputError

HELP = "pose and uncertainty metrics, calibration, report and figures"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
MAX_BOOTSTRAP = 100_000  # replicates: a (B, N) table of counts is drawn at once


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie strictly between 0 and 1, got {text}")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_choice(
        parser,
        "--dataset",
        ("freihand", "ho3d", "sequences"),
        "convention of every input file (HO3D: its joint order, OpenGL); sequences: hands "
        "tracked through synthetic videos (handuq track against handuq synth's labels)",
    )
    parser.add_argument(
        "--gt",
        required=True,
        type=Path,
        help="folder with evaluation_xyz.json and evaluation_verts.json (sequences: the folder "
        "of sequences.json)",
    )
    parser.add_argument(
        "--pred",
        required=True,
        nargs="+",
        metavar="[NAME=]FILE",
        help="pred.json = [xyz_list, verts_list]; NAME=FILE for several methods (sequences: "
        "the folder of handuq track's NAME.jsonl files)",
    )
    parser.add_argument(
        "--split",
        default=None,
        help="sequences only: the split of sequences.json to score (default evaluation)",
    )
    parser.add_argument(
        "--uncertainty",
        nargs="*",
        default=[],
        metavar="[NAME=]FILE",
        help="release JSON ([[21 numbers per sample]]) or .npz with cov, cov_tril or "
        "precision_tril (N,63,63) or joint_cov (N,21,3,3) in m^2 and pred_sha256 (the SHA-256 "
        "of the --pred file); names match --pred",
    )
    add_flag(
        parser,
        "--unpaired",
        "accept an .npz uncertainty without pred_sha256 (another tool's), unchecked",
    )
    add_choice(
        parser,
        "--alignment",
        ("root", "none", "procrustes"),
        "per-joint error frame of the uncertainty metrics (default root)",
    )
    parser.add_argument(
        "--bootstrap",
        type=int,
        default=200,
        metavar="B",
        help=f"bootstrap replicates for the 95%% intervals (0: none; at most {MAX_BOOTSTRAP})",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the bootstrap, the random curve and the recalibration split",
    )
    parser.add_argument(
        "--recalibrate-fraction",
        type=_fraction,
        default=None,
        metavar="F",
        help="share of hands used to fit the covariance scale; the rest is "
        "the test split reported before and after",
    )
    parser.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="NAME=FILE",
        help="a linear map of the 63 joint coordinates for the cross-joint metrics: .npy, "
        ".npz (array 'map'), .txt or .csv with (M, 63) rows; repeatable",
    )
    parser.add_argument(
        "--map-group",
        type=_positive,
        default=3,
        metavar="G",
        help="rows of a --map file per quantity (default 3: 3-D vectors)",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")  # fmt: skip


def _named(values: list[str], option: str, what: str = "method") -> dict[str, Path]:
    """``[NAME=]FILE`` arguments as ``{name: path}``; an unnamed single file is named by its
    stem (``pred`` for ``pred.json``). ``what`` the names stand for, in the errors."""
    named: dict[str, Path] = {}
    for value in values:
        name, sep, path = value.partition("=")
        if not sep:
            if len(values) > 1:
                raise InputError(None, f"{option}: give NAME=FILE for each of several files")
            name, path = Path(value).stem, value
        if not _NAME.match(name):
            raise InputError(None, f"{option}: invalid {what} name {name!r} (letters, digits, _.-)")
        if name in named:
            raise InputError(None, f"{option}: {what} {name!r} given twice")
        named[name] = Path(path)
    return named


def _match_uncertainty(preds: dict[str, Path], values: list[str]) -> dict[str, Path]:
    if not values:
        return {}
    if len(preds) == 1 and len(values) == 1 and "=" not in values[0]:
        return {next(iter(preds)): Path(values[0])}
    named = _named(values, "--uncertainty")
    for name in named:
        if name not in preds:
            raise InputError(named[name], f"--uncertainty name {name!r} matches no --pred")
    return named


def _load_maps(values: list[str], group: int) -> dict:
    """``--map`` files as ``{name: (Q, group, 63)}``, read and checked before any metric."""
    from handuq.evaluation.correlation import DERIVED_MAPS, load_map

    named = _named(values, "--map", "map")
    for name in named:
        if name in DERIVED_MAPS:
            raise InputError(
                named[name], f"--map: {name!r} is a built-in map ({', '.join(DERIVED_MAPS)})"
            )
    return {name: load_map(path, group) for name, path in named.items()}


def _check_split(fraction: float | None, n: int) -> None:
    if fraction is not None and not 0 < round(n * fraction) < n:
        raise InputError(
            None, f"--recalibrate-fraction {fraction} leaves an empty split of {n} hands"
        )


def _check_numbers(bootstrap: int, seed: int) -> None:
    """Refuse a bootstrap too large to draw and a seed outside train's range."""
    from handuq.training.config import check_seed  # imports torch, as the metrics do

    if not 0 <= bootstrap <= MAX_BOOTSTRAP:
        raise InputError(None, f"--bootstrap must be in [0, {MAX_BOOTSTRAP}], got {bootstrap}")
    check_seed("--seed", seed)


def _non_finite(value: object, where: str = "") -> Iterator[tuple[str, float]]:
    """``(key, value)`` of every NaN or infinite float in ``value`` (dotted keys), in order."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _non_finite(item, f"{where}.{key}" if where else str(key))
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            yield from _non_finite(item, f"{where}.{index}")
    elif isinstance(value, float) and not math.isfinite(value):
        yield where, value


def _check_finite_metrics(results: dict, named: dict[str, Path]) -> None:
    """Refuse, before anything is written, a metric that came out NaN or infinite, naming the
    method's file (``named``: its uncertainty file, else its prediction file)."""
    for name, result in results.items():
        for key, value in _non_finite(result.metrics):
            raise InputError(
                named[name],
                f"metric {key} is {value}: not defined for these inputs (an error or "
                "uncertainty that is constant or near 0, or too few hands?); nothing written",
            )


def run(args: argparse.Namespace) -> int:
    if args.dataset == "sequences":
        return _run_sequences(args)
    if args.split is not None:
        raise InputError(None, "--split applies to --dataset sequences only")
    import numpy as np

    from handuq.evaluation import evaluate_method, load_inputs, load_uncertainty, plots
    from handuq.evaluation.report import render_report
    from handuq.fileio import atomic_open, check_writable_folder, write_json

    preds = _named(args.pred, "--pred")
    uncertainties = _match_uncertainty(preds, args.uncertainty)
    maps = _load_maps(args.map, args.map_group)
    _check_numbers(args.bootstrap, args.seed)
    check_writable_folder(args.out)  # before the metrics are computed, not after
    stale = Path(args.out) / "metrics.json"
    if stale.is_file():  # a failed run must not leave an earlier run's metrics looking current
        stale.unlink()
    steps = 2 + 2 * len(preds)
    with tqdm(total=steps, desc="evaluate", unit="step", disable=None, file=sys.stderr) as bar:
        bar.set_postfix_str("reading")
        (gt_joints, gt_vertices), loaded = load_inputs(args.gt, list(preds.values()), args.dataset)
        _check_split(args.recalibrate_fraction, len(gt_joints))
        bar.update()
        results = {}
        for (name, _), (joints, vertices) in zip(preds.items(), loaded, strict=True):
            uncertainty = None
            if name in uncertainties:
                uncertainty = load_uncertainty(
                    uncertainties[name], args.dataset, len(gt_joints), pred_path=preds[name],
                    unpaired=args.unpaired,
                )  # fmt: skip
                _note_unpaired(uncertainties[name], preds[name], uncertainty.paired)
            bar.update()
            bar.set_postfix_str(f"{name}: metrics")
            with np.errstate(all="ignore"):  # what numpy would warn of is refused below
                results[name] = evaluate_method(
                    gt_joints, gt_vertices, joints, vertices, uncertainty,
                    dataset=args.dataset, alignment=args.alignment, bootstrap=args.bootstrap,
                    seed=args.seed, recalibrate_fraction=args.recalibrate_fraction, maps=maps,
                )  # fmt: skip
            bar.update()
        _check_finite_metrics(results, {**preds, **uncertainties})
        bar.set_postfix_str("writing")
        try:
            _write(args, results, plots, render_report, atomic_open, write_json)
        except OSError as error:  # a full disk, say: name the file that failed
            where = error.filename or args.out
            raise HandUQError(f"cannot write to {where}: {error.strerror or error}") from None
        bar.update()
    print(f"wrote {args.out / 'metrics.json'}, report.md and figures")
    return 0


def _note_unpaired(path: Path, pred: Path, paired: bool) -> None:
    """One line on stderr for an ``.npz`` accepted by ``--unpaired`` without its digest."""
    if not paired and path.suffix.lower() == ".npz":
        print(
            f"handuq evaluate: note: {path}: no pred_sha256; evaluated with {pred} unchecked "
            "(--unpaired)",
            file=sys.stderr,
        )


def _write(args, results, plots, render_report, atomic_open, write_json) -> None:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    curves = {name: result.curves for name, result in results.items()}
    with_unc = {name: c for name, c in curves.items() if "sparsification" in c}
    plots.plot_pck(curves, out / "pck.png")
    if with_unc:
        plots.plot_sparsification(with_unc, out / "sparsification.png")
        for name, c in with_unc.items():
            plots.plot_error_uncertainty_histogram(
                c, out / f"error_vs_uncertainty_{name}.png", name
            )
    if any("calibration_observed" in c for c in curves.values()):
        plots.plot_calibration(curves, out / "calibration.png")
    metrics = {name: result.metrics for name, result in results.items()}
    settings = {
        "dataset": args.dataset,
        "alignment": args.alignment,
        "bootstrap replicates": args.bootstrap,
        "seed": args.seed,
    }
    if args.recalibrate_fraction is not None:
        settings["recalibration fraction"] = args.recalibrate_fraction
    if args.map:
        settings["user maps"] = ", ".join(args.map)
    with atomic_open(out / "report.md") as handle:
        handle.write(render_report(metrics, settings) + "\n")
    single = next(iter(metrics.values())) if len(metrics) == 1 else metrics
    write_json(out / "metrics.json", single, pretty=True)


_NOT_FOR_SEQUENCES = {
    "uncertainty": "--uncertainty",
    "unpaired": "--unpaired",
    "recalibrate_fraction": "--recalibrate-fraction",
    "map": "--map",
}


def _run_sequences(args: argparse.Namespace) -> int:
    """``--dataset sequences``: ``OUT/metrics.json`` and ``OUT/report.md`` of the tracked
    videos of one split."""
    from handuq.evaluation.tracks import evaluate_tracks, tracks_report
    from handuq.fileio import atomic_open, check_writable_folder, write_json

    for key, option in _NOT_FOR_SEQUENCES.items():
        if getattr(args, key):
            raise InputError(None, f"{option} does not apply to --dataset sequences")
    if len(args.pred) != 1:
        raise InputError(None, "--pred: give one folder of .jsonl tracks for --dataset sequences")
    tracks = Path(args.pred[0])
    if not tracks.is_dir():
        raise InputError(tracks, "--pred: not a folder of handuq track's .jsonl files")
    split = "evaluation" if args.split is None else args.split
    check_writable_folder(args.out)  # before the metrics are computed, not after
    stale = Path(args.out) / "metrics.json"
    if stale.is_file():  # a failed run must not leave an earlier run's metrics looking current
        stale.unlink()
    metrics = evaluate_tracks(args.gt, split, tracks)
    for name in metrics["pooled"]["incomplete"]:
        block = metrics["sequences"][name]
        print(
            f"handuq evaluate: note: {tracks / (name + '.jsonl')}: {block['num_frames_scored']} "
            f"of {block['num_frames']} frames (a stopped run?); scored those",
            file=sys.stderr,
        )
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        with atomic_open(args.out / "report.md") as handle:
            handle.write(tracks_report(metrics) + "\n")
        write_json(args.out / "metrics.json", metrics, pretty=True)
    except OSError as error:  # a full disk, say: name the file that failed
        where = error.filename or args.out
        raise HandUQError(f"cannot write to {where}: {error.strerror or error}") from None
    print(f"wrote {args.out / 'metrics.json'} and report.md")
    return 0
