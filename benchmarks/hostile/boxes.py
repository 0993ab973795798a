"""Class ``non-finite``: the values of ``predict --boxes``: boxes and cameras ``K``
with NaN, infinities, huge, negative or mistyped numbers, and malformed hand lists."""

from __future__ import annotations

import json

from .cases import Case, Fx, case, put
from .commands import predict_argv

K_OK = [[150, 0, 32], [0, 150, 32], [0, 0, 1]]


BOX = [8, 8, 56, 56]


def hands(hands_json: str, k_json: str = "") -> str:
    """A boxes.json for img.png: its hands, with a camera when ``k_json`` is given."""
    if k_json:
        return '{"img.png": {"hands": ' + hands_json + ', "K": ' + k_json + "}}"
    return '{"img.png": ' + hands_json + "}"


BOX_INPUTS: dict[str, tuple[str, str]] = {
    "K all zero": (hands(json.dumps([BOX]), json.dumps([[0, 0, 0]] * 3)), "refuse"),
    "K negative focal": (hands(json.dumps([BOX]), "[[-150,0,32],[0,-150,32],[0,0,1]]"), "refuse"),
    "K NaN": (hands(json.dumps([BOX]), "[[NaN,0,32],[0,150,32],[0,0,1]]"), "refuse"),
    "K 1e999": (hands(json.dumps([BOX]), "[[1e999,0,32],[0,150,32],[0,0,1]]"), "refuse"),
    "K focal 1e308": (hands(json.dumps([BOX]), "[[1e308,0,32],[0,1e308,32],[0,0,1]]"), "either"),
    "K last row zero": (hands(json.dumps([BOX]), "[[150,0,32],[0,150,32],[0,0,0]]"), "refuse"),
    "K 2x2": (hands(json.dumps([BOX]), "[[1,0],[0,1]]"), "refuse"),
    "K strings": (
        hands(json.dumps([BOX]), json.dumps([[str(v) for v in r] for r in K_OK])),
        "refuse",
    ),
    "K null": (hands(json.dumps([BOX]), "null"), "either"),
    "box 1e308": ('{"img.png": [[1e308, 1e308, 1e308, 1e308]]}', "refuse"),
    "box 0..1e308": ('{"img.png": [[0, 0, 1e308, 1e308]]}', "either"),
    "box -1e308..1e308": ('{"img.png": [[-1e308, -1e308, 1e308, 1e308]]}', "either"),
    "box NaN": ('{"img.png": [[NaN, 8, 56, 56]]}', "refuse"),
    "box Infinity": ('{"img.png": [[8, 8, Infinity, 56]]}', "refuse"),
    "box 1e999": ('{"img.png": [[8, 8, 1e999, 56]]}', "refuse"),
    "box -Infinity": ('{"img.png": [[-Infinity, 8, 56, 56]]}', "refuse"),
    "box negative size": ('{"img.png": [[56, 56, 8, 8]]}', "refuse"),
    "box zero size": ('{"img.png": [[8, 8, 8, 8]]}', "refuse"),
    "box 1e-300 wide": ('{"img.png": [[8, 8, 8.000000000000001, 56]]}', "either"),
    "box off the image": ('{"img.png": [[1000, 1000, 1100, 1100]]}', "refuse"),
    "box 10**400 (an int)": ('{"img.png": [[0, 0, 1' + "0" * 400 + ", 56]]}", "refuse"),
    "box 3 numbers": ('{"img.png": [[8, 8, 56]]}', "refuse"),
    "box 6 numbers": ('{"img.png": [[8, 8, 56, 56, 1, 1]]}', "refuse"),
    "box strings": ('{"img.png": [["8", "8", "56", "56"]]}', "refuse"),
    "box true": ('{"img.png": [[true, true, true, true]]}', "refuse"),
    "box null": ('{"img.png": [[null, 8, 56, 56]]}', "refuse"),
    "box nested": ('{"img.png": [[[8, 8], [56, 56]]]}', "refuse"),
    "box an object without box": ('{"img.png": [{"is_right": true}]}', "refuse"),
    "is_right a string": ('{"img.png": [{"box": [8, 8, 56, 56], "is_right": "no"}]}', "refuse"),
    "is_right 2": ('{"img.png": [{"box": [8, 8, 56, 56], "is_right": 2}]}', "refuse"),
    "fifth element 0.5": ('{"img.png": [[8, 8, 56, 56, 0.5]]}', "refuse"),
    "hands a number": ('{"img.png": 7}', "refuse"),
    "hands null": ('{"img.png": null}', "refuse"),
    "hands an empty list": ('{"img.png": []}', "either"),
}


def box_cases(fx: Fx) -> list[Case]:
    return [
        case(
            f"predict --boxes {name}",
            "non-finite",
            predict_argv(fx, "{C}/out", "--boxes", "{C}/boxes.json"),
            setup=put("boxes.json", text),
            expect=expect,
        )
        for name, (text, expect) in BOX_INPUTS.items()
    ]
