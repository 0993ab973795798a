"""Class ``bounded-reader``: the files that ``predict --boxes`` and ``evaluate``
(``--pred``, ``--gt``, ``--uncertainty``, ``--map``) read, as ``/dev/zero``, FIFOs, folders,
empty, 25 MB, nested 10,000 deep, with a key twice, in another encoding or truncated."""

from __future__ import annotations

import functools

from .cases import (
    DEEP,
    DEEP_LIST,
    DEEP_OBJECT,
    Case,
    Fx,
    Setup,
    case,
    fifo,
    folder,
    link,
    put,
    root_with,
)
from .commands import evaluate_argv, predict_argv
from .fixtures import fixture_pred


def huge_json(root: str) -> bytes:
    """25 MB: a long string under an unknown key, then a valid entry."""
    return b'{"junk": "' + b"x" * (25 * 2**20) + b'", "img.png": [[8, 8, 56, 56]]}'


def padded_pred(root: str) -> bytes:
    """The fixture's pred.json, valid, after 25 MB of spaces."""
    return b" " * (25 * 2**20) + fixture_pred(root).encode()


def input_file_variants(valid: str) -> dict[str, tuple[Setup, str]]:
    """Careless input files at ``{C}/NAME`` (the name of ``valid``): name -> (setup, expected)."""
    name = valid
    return {
        "/dev/zero": (link(name, "/dev/zero"), "refuse"),
        "a folder": (folder(name), "refuse"),
        "an empty file": (put(name, b""), "refuse"),
        "a FIFO": (fifo(name), "refuse"),
        "not UTF-8": (put(name, b'{"r\xe9sum\xe9": [1, 2]}'), "refuse"),
        "nested 10,000 deep (lists)": (put(name, DEEP_LIST), "refuse"),
        "nested 10,000 deep (objects)": (put(name, DEEP_OBJECT), "refuse"),
        "10,000 unbalanced '['": (put(name, "[" * DEEP), "refuse"),
        "a 5000-digit integer": (put(name, "[" + "1" * 5000 + "]"), "refuse"),
        "a key twice": (put(name, '{"a": 1, "a": 2}'), "refuse"),
        "truncated JSON": (put(name, '{"img.png": [[8, 8, 5'), "refuse"),
    }


def boxes_reader_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    argv = predict_argv(fx, "{C}/out", "--boxes", "{C}/boxes.json")
    cases = [
        case(f"predict --boxes {name}", k, argv, setup=setup, expect=expect)
        for name, (setup, expect) in input_file_variants("boxes.json").items()
    ]
    extra = {
        "nested 10,000 deep under the image": (
            put("boxes.json", '{"img.png": ' + DEEP_LIST + "}"),
            "refuse",
        ),
        "img.png twice": (
            put("boxes.json", '{"img.png": [[8, 8, 56, 56]], "img.png": []}'),
            "refuse",
        ),
        "hands twice": (
            put("boxes.json", '{"img.png": {"hands": [[8, 8, 56, 56]], "hands": []}}'),
            "refuse",
        ),
        "25 MB": (put("boxes.json", functools.partial(huge_json, fx.root)), "refuse"),
        "UTF-16": (put("boxes.json", '{"img.png": [[8, 8, 56, 56]]}'.encode("utf-16")), "either"),
        "UTF-8 BOM": (put("boxes.json", b'\xef\xbb\xbf{"img.png": [[8, 8, 56, 56]]}'), "either"),
        "a top-level list": (put("boxes.json", "[[8, 8, 56, 56]]"), "refuse"),
        "NaN at the top": (put("boxes.json", "NaN"), "refuse"),
        "YAML": (put("boxes.json", "img.png: [[8, 8, 56, 56]]\n"), "refuse"),
    }
    cases += [
        case(f"predict --boxes {name}", k, argv, setup=setup, expect=expect)
        for name, (setup, expect) in extra.items()
    ]
    return cases


def evaluate_reader_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    cases = [
        case(
            f"evaluate --pred {name}",
            k,
            evaluate_argv(fx, "{C}/out", pred="{C}/pred.json", unc=""),
            setup=setup,
            expect=expect,
        )
        for name, (setup, expect) in input_file_variants("pred.json").items()
    ]
    pred = functools.partial(fixture_pred, fx.root)
    more = {
        "25 MB of spaces, then valid": (
            put("pred.json", functools.partial(padded_pred, fx.root)),
            "either",
        ),
        "UTF-16": (put("pred.json", lambda: pred().encode("utf-16")), "either"),
        "truncated (half the bytes)": (
            put("pred.json", lambda: pred()[: len(pred()) // 2]),
            "refuse",
        ),
    }
    cases += [
        case(
            f"evaluate --pred {name}",
            k,
            evaluate_argv(fx, "{C}/out", pred="{C}/pred.json", unc=""),
            setup=setup,
            expect=expect,
        )
        for name, (setup, expect) in more.items()
    ]
    data = fx.p("data")
    gt_files = {
        "evaluation_xyz.json nested 10,000 deep": (
            root_with("gt", data, "evaluation_xyz.json", put("gt/evaluation_xyz.json", DEEP_LIST))
        ),
        "evaluation_xyz.json -> /dev/zero": (
            root_with(
                "gt", data, "evaluation_xyz.json", link("gt/evaluation_xyz.json", "/dev/zero")
            )
        ),
        "evaluation_xyz.json a FIFO": (
            root_with("gt", data, "evaluation_xyz.json", fifo("gt/evaluation_xyz.json"))
        ),
        "evaluation_verts.json missing": (
            root_with("gt", data, "evaluation_verts.json", lambda cdir: None)
        ),
        "evaluation_xyz.json a key twice": (
            root_with(
                "gt",
                data,
                "evaluation_xyz.json",
                put("gt/evaluation_xyz.json", '[{"a": 1, "a": 2}]'),
            )
        ),
    }
    cases += [
        case(f"evaluate --gt {name}", k, evaluate_argv(fx, "{C}/out", gt="{C}/gt"), setup=setup)
        for name, setup in gt_files.items()
    ]
    cases += [
        case("evaluate --gt /dev/zero", k, evaluate_argv(fx, "{C}/out", gt="/dev/zero")),
        case(
            "evaluate --gt a file",
            k,
            evaluate_argv(fx, "{C}/out", gt="{C}/gt"),
            setup=put("gt", "a file\n"),
        ),
    ]
    for name, setup in (
        ("nested 10,000 deep", put("unc.json", DEEP_LIST)),
        ("/dev/zero", link("unc.json", "/dev/zero")),
        ("a FIFO", fifo("unc.json")),
    ):
        cases.append(
            case(
                f"evaluate --uncertainty JSON {name}",
                k,
                evaluate_argv(fx, "{C}/out", unc="{C}/unc.json"),
                setup=setup,
            )
        )
    maps = {
        "map.npy -> /dev/zero": ("map.npy", link("map.npy", "/dev/zero")),
        "map.npy a folder": ("map.npy", folder("map.npy")),
        "map.csv empty": ("map.csv", put("map.csv", b"")),
        "map.csv with nan": ("map.csv", put("map.csv", ",".join(["nan"] + ["0"] * 62) + "\n")),
        "map.txt garbage": ("map.txt", put("map.txt", b"\x00\xff garbage \x01\n")),
        "map.csv of 1e308": ("map.csv", put("map.csv", "\n".join([",".join(["1e308"] * 63)] * 3))),
    }
    cases += [
        case(
            f"evaluate --map {name}",
            k,
            evaluate_argv(fx, "{C}/out", "--map", f"m={{C}}/{rel}"),
            setup=setup,
            expect="either" if "1e308" in name else "refuse",
        )
        for name, (rel, setup) in maps.items()
    ]
    return cases
