"""The signal policy: ``signals.held`` delivers a stop signal that arrives while a block
writes when the block ends, whatever point of the block it reached; a stop that Python drops
is delivered again; and the policy covers the interpreter's shutdown."""

import signal
import subprocess
import sys
import textwrap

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


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60
    )


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_during_the_interpreters_shutdown_is_reported_with_its_exit_code(signum):
    # the command has ended; an atexit callback (as multiprocessing's pool join is) then gets
    # the signal: one stop line and 128 + signum, not an "Exception ignored" traceback, exit 0
    done = _python(f"""
        import atexit, os, sys
        from handuq import cli, signals
        signals.install()  # the exit check registered first, as the console script's is
        atexit.register(lambda: os.kill(os.getpid(), {int(signum)}))
        sys.argv = ["handuq", "--version"]
        cli.console()
    """)
    assert done.returncode == 128 + signum
    assert done.stderr == f"handuq: stopped by {signal.Signals(signum).name}\n"


def test_after_the_exit_check_the_stop_signals_are_ignored():
    # registered before the command, this callback runs after the policy's exit check, where
    # Python's own handlers are about to go (the interpreter restores the default action)
    done = _python("""
        import atexit, os, signal, sys
        from handuq import cli, signals
        def late():
            print([signal.getsignal(s) == signal.SIG_IGN for s in signals.STOP_SIGNALS])
            os.kill(os.getpid(), signal.SIGTERM)
        atexit.register(late)
        sys.argv = ["handuq", "--version"]
        cli.console()
    """)
    assert (done.returncode, done.stderr) == (0, "")
    assert done.stdout.splitlines()[-1] == "[True, True, True]"


def test_a_stop_that_python_drops_is_delivered_again():
    # raised in a destructor (as in the import system's weakref callbacks), Stopped cannot
    # propagate; the policy delivers the signal again to the code that runs next
    done = _python("""
        import os, signal, time
        from handuq import signals
        signals.install()
        class Doomed:
            def __del__(self):
                os.kill(os.getpid(), signal.SIGTERM)
        try:
            Doomed()
            time.sleep(5)
            print("not stopped")
        except signals.Stopped as stop:
            print("stopped by", stop.signum)
    """)
    assert (done.stdout, done.stderr) == ("stopped by 15\n", "")


def test_a_stop_caught_and_dropped_by_a_command_still_ends_it(monkeypatch, capsys):
    from handuq import cli

    def swallowing(argv, command):
        try:
            signal.raise_signal(signal.SIGHUP)
        except BaseException:  # noqa: BLE001 - a library that drops everything
            pass
        return 0

    previous = {s: signal.getsignal(s) for s in signals.STOP_SIGNALS}
    monkeypatch.setattr(cli, "_dispatch", swallowing)
    try:
        assert cli.main(["--version"]) == 128 + signal.SIGHUP
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    assert capsys.readouterr().err == "handuq: stopped by SIGHUP\n"


def test_a_command_run_in_process_hands_the_signals_back():
    """``cli.main`` inside a longer-lived program (a test, a notebook): afterwards a stop signal
    acts as the program's own handler says, and the process exits with its own code. Catches
    the command's record-only handler left in place (the signal swallowed, exit 130 later)."""
    done = _python("""
        import os, signal, sys, time
        from handuq import cli
        cli.main(["--version"])
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
            print("swallowed")
        except KeyboardInterrupt:
            print("interrupted")
        sys.exit(0)
    """)
    assert (done.returncode, done.stdout.splitlines()[-1], done.stderr) == (0, "interrupted", "")
