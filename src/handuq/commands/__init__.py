"""One thin module per ``handuq`` command (see :mod:`handuq.cli`)."""
