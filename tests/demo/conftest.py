import pytest

from handuq.cli import main


@pytest.fixture(scope="session")
def demo_out(tmp_path_factory):
    """A finished run of ``handuq demo --preset tiny`` (the CI smoke test), shared by the demo's
    tests."""
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--preset", "tiny", "--out", str(out), "--no-progress"]) == 0
    return out
