"""The head facts read from the head modules' source agree with the imported registry."""

from handuq.uncertainty import head_kinds
from handuq.uncertainty.heads import HEADS, recommended_kind


def test_the_source_read_facts_are_the_registrys():
    facts = head_kinds.head_facts()
    assert tuple(facts) == tuple(HEADS)  # the same kinds, in the same order
    for kind, head in HEADS.items():
        assert (facts[kind].in_release, facts[kind].recommended) == (
            head.in_release,
            head.recommended,
        ), kind
    assert head_kinds.recommended_head() == recommended_kind()
    assert head_kinds.release_heads() == tuple(k for k, h in HEADS.items() if h.in_release)
