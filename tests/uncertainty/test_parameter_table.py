"""The paper's Table 1: its formulas, and our heads' counts measured without allocating."""

from handuq.uncertainty.heads import HEAD_KINDS, HEADS, make_head
from handuq.uncertainty.parameter_table import measured_count, millions, paper_formula, table_rows


def test_paper_values_of_table_1():
    # Table 1 of the paper, d_f = 1024, d_o = 63
    expected = {"deterministic": 64_512, "diagonal": 129_024, "full": 4_128_768, "ours": 132_993}
    for kind, value in expected.items():
        assert paper_formula(kind, 1024, 63)[1] == value
    assert millions(132_993) == "0.133M"


def test_measured_count_does_not_allocate_and_matches_real_heads():
    for kind in HEAD_KINDS:
        out_dim = 63 if HEADS[kind].joints_only else 12
        real = sum(p.numel() for p in make_head(kind, 40, out_dim=out_dim).parameters())
        assert measured_count(kind, 40, out_dim) == real
    rows = {r.kind: r for r in table_rows(1024, 2334)}
    assert rows["full"].measured_count == 1025 * (2334 + 2334 * 2335 // 2)
    for kind in HEAD_KINDS:  # a head that cannot take 778 vertices is left out
        assert (kind in rows) == (not HEADS[kind].joints_only)


def test_every_formula_counts_the_heads_weights():
    """Each head's formula (weights, mean readout included) is its measured count less one
    bias per readout output: ``formula / d_f`` outputs where the head has only readouts."""
    d_f, d_o = 1024, 63
    for row in table_rows(d_f, d_o):
        biases = row.measured_count - row.paper_count
        if row.kind == "full":  # Table 1 counts d_o^2 outputs, the head a Cholesky factor's
            continue
        if row.kind == "ours":  # two readouts and the bias-free d_o x d_o W
            assert biases == 2 * d_o
            continue
        assert row.paper_count % d_f == 0 and biases == row.paper_count // d_f, row.kind
