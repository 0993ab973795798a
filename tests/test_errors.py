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
