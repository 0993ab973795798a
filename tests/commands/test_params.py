"""``handuq params``: Table 1 of the paper beside the measured head sizes."""

import pytest

from handuq.cli import main
from handuq.uncertainty.heads import HEAD_KINDS, make_head


def test_prints_table_1_with_measured_counts(capsys):
    assert main(["params", "--in-features", "1024", "--out-dim", "63"]) == 0
    out = capsys.readouterr().out
    for value in ("0.065M", "0.129M", "4.129M", "0.133M"):
        assert value in out
    for kind in HEAD_KINDS:
        count = sum(p.numel() for p in make_head(kind, 1024).parameters())
        assert f"{count:,}" in out
    assert "2,130,975" in out  # Full with a Cholesky factor: 2.131M, not 4.129M
    assert "not d_o^2" in out


@pytest.mark.parametrize("argv", [["--out-dim", "64"], ["--in-features", "0"]])
def test_bad_arguments_exit_2_with_one_line(argv, capsys):
    assert main(["params", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err and "Traceback" not in err
