"""The paper's Table 1: its formulas, and our heads' counts measured without allocating."""

from handuq.uncertainty.heads import HEAD_KINDS, make_head
from handuq.uncertainty.parameter_table import measured_count, millions, paper_formula, table_rows


def test_paper_values_of_table_1():
    # Table 1 of the paper, d_f = 1024, d_o = 63
    expected = {"deterministic": 64_512, "diagonal": 129_024, "full": 4_128_768, "ours": 132_993}
    for kind, value in expected.items():
        assert paper_formula(kind, 1024, 63)[1] == value
    assert millions(132_993) == "0.133M"


def test_measured_count_does_not_allocate_and_matches_real_heads():
    for kind in HEAD_KINDS:
        real = sum(p.numel() for p in make_head(kind, 40, out_dim=12).parameters())
        assert measured_count(kind, 40, 12) == real
    full = next(r for r in table_rows(1024, 2334) if r.kind == "full")
    assert full.measured_count == 1025 * (2334 + 2334 * 2335 // 2)
