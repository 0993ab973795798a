"""Class ``non-finite``: the contents of ``evaluate``'s ``--pred`` JSON and
``--uncertainty`` JSON and ``.npz`` files: non-finite, huge, mistyped or misshapen values,
covariances that are not positive definite, a missing or wrong ``pred_sha256``, a zip bomb."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .cases import Case, Fx, case, npz_bytes, put
from .commands import evaluate_argv
from .fixtures import fixture_joint_cov, fixture_pred, fixture_sha

SENTINEL = 123456.789012


def mutated_pred(root: str, change: Callable[[list], Any], replace: str = "") -> bytes:
    """The fixture's pred.json changed by ``change`` (which may return a new object); with
    ``replace``, the :data:`SENTINEL` number in the text becomes that token."""
    data = json.loads(fixture_pred(root))
    result = change(data)
    text = json.dumps(data if result is None else result)
    if replace:
        text = text.replace(repr(SENTINEL), replace)
    return text.encode()


def set_first(value: Any) -> Callable[[list], None]:
    def change(data: list) -> None:
        data[0][0][0][0] = value

    return change


def pred_mutations() -> dict[str, tuple[Callable[[list], Any], str, str]]:
    """name -> (change, token for the sentinel, expected)."""

    def drop_joint(d: list) -> None:
        d[0][0] = d[0][0][:20]

    def four_numbers(d: list) -> None:
        d[0][0][5] = [*d[0][0][5], 0.0]

    def integers(d: list) -> None:
        d[0] = [[[round(v) for v in joint] for joint in sample] for sample in d[0]]

    def vertex(value: Any) -> Callable[[list], None]:
        def change(d: list) -> None:
            d[1][3][100][2] = value

        return change

    def deeper(d: list) -> None:
        d[0][0][0][0] = [d[0][0][0][0]]

    return {
        "coordinate 1e300": (set_first(1e300), "", "refuse"),
        "coordinate -1e300": (set_first(-1e300), "", "refuse"),
        "coordinate 1e30": (set_first(1e30), "", "refuse"),
        "coordinate NaN": (set_first(float("nan")), "", "refuse"),
        "coordinate Infinity": (set_first(float("inf")), "", "refuse"),
        "coordinate 1e999": (set_first(SENTINEL), "1e999", "refuse"),
        "coordinate 10**400 (an int)": (set_first(SENTINEL), "1" + "0" * 400, "refuse"),
        "coordinate true": (set_first(True), "", "refuse"),
        "coordinate false": (set_first(False), "", "refuse"),
        "coordinate a string": (set_first("0.1"), "", "refuse"),
        "coordinate null": (set_first(None), "", "refuse"),
        "coordinate an object": (set_first({"x": 0.1}), "", "refuse"),
        "coordinate one level deeper": (deeper, "", "refuse"),
        "vertex NaN": (vertex(float("nan")), "", "refuse"),
        "vertex null": (vertex(None), "", "refuse"),
        "vertex 1e300": (vertex(1e300), "", "refuse"),
        "20 joints in sample 0": (drop_joint, "", "refuse"),
        "4 numbers for one joint": (four_numbers, "", "refuse"),
        "15 samples": (lambda d: [d[0][:15], d[1][:15]], "", "refuse"),
        "17 samples": (lambda d: [d[0] + d[0][:1], d[1] + d[1][:1]], "", "refuse"),
        "15 vertex sets": (lambda d: [d[0], d[1][:15]], "", "refuse"),
        "only the joints": (lambda d: [d[0]], "", "refuse"),
        "three lists": (lambda d: [d[0], d[1], d[1]], "", "refuse"),
        "an empty list": (lambda d: [], "", "refuse"),
        "two empty lists": (lambda d: [[], []], "", "refuse"),
        "an object": (lambda d: {"xyz": d[0], "verts": d[1]}, "", "refuse"),
        "a number": (lambda d: 3, "", "refuse"),
        "integer coordinates": (integers, "", "either"),
    }


def evaluate_pred_cases(fx: Fx) -> list[Case]:
    cases = []
    for name, (change, token, expect) in pred_mutations().items():
        data = functools.partial(mutated_pred, fx.root, change, token)
        cases.append(
            case(
                f"evaluate --pred {name}",
                "non-finite",
                evaluate_argv(fx, "{C}/out", pred="{C}/pred.json", unc=""),
                setup=put("pred.json", data),
                expect=expect,
            )
        )
    return cases


def release_uncertainty(value: Any = 1e-4, count: int = 16, per_sample: int = 21) -> str:
    rows = [[1e-4 * (1 + (i * 5 + j) % 7) for j in range(per_sample)] for i in range(count)]
    rows[0][3] = value
    return json.dumps([rows])


UNCERTAINTY_JSON: dict[str, tuple[str, str]] = {
    "NaN": (release_uncertainty(float("nan")), "refuse"),
    "Infinity": (release_uncertainty(float("inf")), "refuse"),
    "zero": (release_uncertainty(0.0), "refuse"),
    "negative": (release_uncertainty(-1e-4), "refuse"),
    "1e300": (release_uncertainty(1e300), "either"),
    "1e-300": (release_uncertainty(1e-300), "either"),
    "a string": (release_uncertainty("0.1"), "refuse"),
    "true": (release_uncertainty(True), "refuse"),
    "null": (release_uncertainty(None), "refuse"),
    "all zero": (json.dumps([[[0.0] * 21 for _ in range(16)]]), "refuse"),
    "20 numbers per sample": (release_uncertainty(per_sample=20), "refuse"),
    "15 samples": (release_uncertainty(count=15), "refuse"),
    "not wrapped in a list": (json.dumps(json.loads(release_uncertainty())[0]), "refuse"),
}


def uncertainty_json_cases(fx: Fx) -> list[Case]:
    return [
        case(
            f"evaluate --uncertainty JSON {name}",
            "non-finite",
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.json"),
            setup=put("unc.json", text),
            expect=expect,
        )
        for name, (text, expect) in UNCERTAINTY_JSON.items()
    ]


def npz_variants(root: str) -> dict[str, tuple[Callable[[], bytes], str]]:
    """name -> (the .npz bytes, expected); ``pred_sha256`` pairs them with the fixture's pred."""
    sha = functools.partial(fixture_sha, root)
    cov = functools.partial(fixture_joint_cov, root)
    eye3 = np.broadcast_to(np.eye(3), (16, 21, 3, 3))
    eye63 = np.broadcast_to(np.eye(63), (16, 63, 63))

    def with_cov(make: Callable[[], np.ndarray], key: str = "joint_cov") -> Callable[[], bytes]:
        return lambda: npz_bytes(**{key: make(), "pred_sha256": np.array(sha())})

    def one(value: float) -> Callable[[], np.ndarray]:
        def make() -> np.ndarray:
            c = cov().copy()
            c[2, 4, 1, 1] = value
            return c

        return make

    def asymmetric() -> np.ndarray:
        c = cov().copy()
        c[0, 0, 0, 1] += 1e-3
        return c

    def truncated() -> bytes:
        data = Path(root, "pred", "uncertainty.npz").read_bytes()
        return data[: len(data) // 2]

    def tril_negative() -> np.ndarray:
        t = np.array(eye63) * 1e-2
        t[1, 5, 5] = -1e-2
        return t

    return {
        "joint_cov all zero": (with_cov(lambda: np.zeros((16, 21, 3, 3))), "refuse"),
        "joint_cov one NaN": (with_cov(one(float("nan"))), "refuse"),
        "joint_cov one inf": (with_cov(one(float("inf"))), "refuse"),
        "joint_cov one negative variance": (with_cov(one(-1e-4)), "refuse"),
        "joint_cov -I": (with_cov(lambda: -np.array(eye3)), "refuse"),
        "joint_cov not symmetric": (with_cov(asymmetric), "refuse"),
        "joint_cov 1e300 I": (with_cov(lambda: 1e300 * eye3), "either"),
        "joint_cov 1e-300 I": (with_cov(lambda: 1e-300 * eye3), "either"),
        "joint_cov shape (16, 21, 3)": (with_cov(lambda: np.ones((16, 21, 3))), "refuse"),
        "joint_cov 15 samples": (with_cov(lambda: cov()[:15]), "refuse"),
        "joint_cov bool": (with_cov(lambda: np.ones((16, 21, 3, 3), bool)), "refuse"),
        "joint_cov complex": (with_cov(lambda: cov().astype(complex)), "refuse"),
        "joint_cov strings": (with_cov(lambda: cov().astype(str)), "refuse"),
        "cov (16, 63, 63) zero": (with_cov(lambda: np.zeros((16, 63, 63)), "cov"), "refuse"),
        "cov_tril negative diagonal": (with_cov(tril_negative, "cov_tril"), "refuse"),
        "precision_tril zero": (
            with_cov(lambda: np.zeros((16, 63, 63)), "precision_tril"),
            "refuse",
        ),
        "precision_tril 1e-200 I (cov 1e400)": (
            with_cov(lambda: 1e-200 * eye63, "precision_tril"),
            "either",
        ),
        "no pred_sha256": (lambda: npz_bytes(joint_cov=cov()), "refuse"),
        "pred_sha256 of another file": (
            lambda: npz_bytes(joint_cov=cov(), pred_sha256=np.array("0" * 64)),
            "refuse",
        ),
        "pred_sha256 a number array": (
            lambda: npz_bytes(joint_cov=cov(), pred_sha256=np.arange(3.0)),
            "refuse",
        ),
        "no arrays at all": (lambda: npz_bytes(), "refuse"),
        "truncated (half the bytes)": (truncated, "refuse"),
        "a text file named .npz": (lambda: b"not an archive\n", "refuse"),
    }


def uncertainty_npz_cases(fx: Fx) -> list[Case]:
    cases = [
        case(
            f"evaluate --uncertainty npz {name}",
            "non-finite",
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
            setup=put("unc.npz", make),
            expect=expect,
        )
        for name, (make, expect) in npz_variants(fx.root).items()
    ]
    for name, npz in (
        ("a zip bomb (1.6 GB of zeros)", "bomb.npz"),
        ("a header claiming 10**9 samples", "claim.npz"),
    ):
        cases.append(
            case(
                f"evaluate --uncertainty npz {name}",
                "non-finite",
                evaluate_argv(fx, "{C}/out", unc=fx.p(npz)),
                timeout=240,
            )
        )
    return cases
