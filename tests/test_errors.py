import pytest
import torch

from handuq.errors import InputError, report_error


def test_a_failed_torch_allocation_reads_as_not_enough_memory():
    """torch's CPU allocator raises a RuntimeError (``[enforce fail at alloc_cpu.cpp...]
    DefaultCPUAllocator: can't allocate memory ...``), which the CLI showed as ``unexpected
    RuntimeError``. Catches the allocator's messages not being recognised."""
    with pytest.raises(RuntimeError) as info:
        torch.empty(2**60, dtype=torch.uint8)
    line = report_error(info.value)
    assert line.startswith("not enough memory for this input: ")
    assert line.endswith("(HANDUQ_TRACEBACK=1 shows where)") and "\n" not in line


@pytest.mark.parametrize(
    "error, line",
    [
        (InputError("a.json", "joints: NaN", 3), "a.json: sample 3: joints: NaN"),
        (FileNotFoundError(2, "No such file or directory", "x.yaml"),
         "x.yaml: No such file or directory"),
        (MemoryError(), "not enough memory for this input (HANDUQ_TRACEBACK=1 shows where)"),
        (RuntimeError("shape mismatch\nmore"),
         "unexpected RuntimeError: shape mismatch (HANDUQ_TRACEBACK=1 shows where)"),
    ],
)  # fmt: skip
def test_every_error_is_one_line(error, line):
    assert report_error(error) == line


@pytest.mark.parametrize(
    "error, line",
    [
        (InputError("set/a\nb.tar", "k\rl.data.pyd: hand 0: scale: 0 is not > 0"),
         "set/a\\nb.tar: k\\rl.data.pyd: hand 0: scale: 0 is not > 0"),
        (FileNotFoundError(2, "No such file or directory", "x\x1b[31m.yaml"),
         "x\\x1b[31m.yaml: No such file or directory"),
        (ValueError("bad name 'r\udce9sum\u00e9'"), "bad name 'r\\udce9sum\u00e9'"),
    ],
    ids=["newline and return", "an escape sequence", "an undecodable byte"],
)  # fmt: skip
def test_names_are_escaped_so_every_message_is_one_printable_line(error, line):
    assert report_error(error) == line
    line.encode("utf-8")  # printable in any locale: no lone surrogate left
    if isinstance(error, InputError):
        assert str(error) == line


def test_other_libraries_warnings_are_held_and_handuqs_shown():
    """numpy's overflow warning (3 lines before an error) is held; handuq's own is shown."""
    import warnings

    import numpy as np

    from handuq.errors import held_warnings

    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        with held_warnings() as held:
            np.float64(1e300) * np.float64(1e300)  # noqa: B018 - numpy warns of the overflow
            exec("import warnings; warnings.warn('skipped a sample')", {"__name__": "handuq.x"})
        assert [str(w.message) for w in shown] == ["skipped a sample"]
        assert ["overflow" in str(m.message) for m in held.messages] == [True]
        held.show()
        assert len(shown) == 2 and "overflow" in str(shown[1].message)
