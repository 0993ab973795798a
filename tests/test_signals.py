"""``signals.held``: a stop signal that arrives while a block writes is delivered when the
block ends, whatever point of the block it reached."""

import signal

import pytest

from handuq import signals


@pytest.fixture
def policy():
    previous = {s: signal.getsignal(s) for s in signals.STOP_SIGNALS}
    signals.install()
    yield
    for signum, handler in previous.items():
        signal.signal(signum, handler)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_inside_the_block_stops_after_it(policy, signum):
    steps = []
    with pytest.raises(signals.Stopped) as stopped:
        with signals.held():
            steps.append("first half")
            signal.raise_signal(signum)
            steps.append("second half")  # not cut
    assert steps == ["first half", "second half"] and stopped.value.signum == signum


def test_the_first_of_two_signals_is_the_one_reported_and_blocks_nest(policy):
    steps = []
    with pytest.raises(signals.Stopped) as stopped:
        with signals.held():
            with signals.held():
                signal.raise_signal(signal.SIGTERM)
                steps.append("inner")
            signal.raise_signal(signal.SIGINT)
            steps.append("outer")
    assert steps == ["inner", "outer"] and stopped.value.signum == signal.SIGTERM


def test_outside_the_block_a_signal_stops_at_once(policy):
    with signals.held():
        pass
    with pytest.raises(signals.Stopped):
        signal.raise_signal(signal.SIGTERM)
