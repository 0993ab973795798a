"""How a run fails: SIGTERM in ``handuq pretrain``, a resume with another config, an update
that makes the weights non-finite, a config value training would refuse.

The CLI tests run ``handuq`` in a subprocess (or in-process through :func:`handuq.cli.main`
where nothing trains); the ordering test trains in-process so that a callback can break one
update on purpose.
"""

from __future__ import annotations

import shlex
import signal

import lightning.pytorch as pl
import pytest
import torch
from training_helpers import (
    base_overrides,
    cli_command,
    global_step,
    non_finite_tensors,
    run_train,
    start_and_signal,
    train_process,
)

from handuq.cli import main
from handuq.errors import HandUQError, InputError
from handuq.training.config import config_to_dict, load_config, save_config
from handuq.training.module import NonFiniteWeightsError
from handuq.training.run import check_resumed_config, train


def _pretrain_overrides() -> list[str]:
    """The pretrain preset cut down: 4 rendered hands a step, no loader workers, no validation
    before step 200 (the run is stopped long before)."""
    return [
        "data.train.0.hands=64",
        "data.val.0.hands=8",
        "data.batch_size=4",
        "data.val_batch_size=8",
        "data.num_workers=0",
        "trainer.max_steps=200",
        "trainer.val_every_steps=200",
        "trainer.checkpoint_every_steps=2",
        "trainer.accelerator=cpu",
    ]


@pytest.mark.parametrize(
    "signum, workers, group",
    [  # SIGTERM to the process alone: train's test_sigterm_saves_a_checkpoint_and_exits_143
        (signal.SIGTERM, 1, True),
        (signal.SIGINT, 1, True),
        (signal.SIGHUP, 0, False),
    ],
    ids=["sigterm-group", "ctrl-c-group", "sighup-process"],
)
def test_a_stop_signal_saves_pretrain_at_the_step_and_prints_the_resume_command(
    tmp_path, signum, workers, group
):
    """``handuq pretrain`` stopped by SIGTERM, SIGINT (Ctrl-C: the whole foreground process
    group) or SIGHUP: ``last.ckpt`` saved at the current step, exit ``128 + signum`` (143, 130,
    129), one line with the signal, the step, the checkpoint and the ``--resume`` command. When
    the whole process group gets the signal the loader workers must not die of it first, or
    the run ends in a DataLoader error without the save.

    Catches the loader workers acting on SIGINT, Lightning's own Ctrl-C handling (exit 1, no
    save, no resume line), a message without the signal, the step or the command.
    """
    out = tmp_path / "pretrain"
    overrides = [*_pretrain_overrides(), f"data.num_workers={workers}"]
    command = cli_command("pretrain", out, overrides)
    process = start_and_signal(command, out, signum, group=group)
    stdout, stderr = process.communicate()
    assert process.returncode == 128 + signum, stderr[-4000:]
    last = out / "checkpoints" / "last.ckpt"
    name = signal.Signals(signum).name
    assert (
        f"handuq pretrain: stopped by {name} at step {global_step(last)}; saved {last}; "
        f"resume: handuq pretrain --out {shlex.quote(str(out))} --resume"
    ) in stderr.splitlines()
    assert "Traceback" not in stderr
    assert stdout == ""


def test_resume_with_another_config_is_refused_and_config_yaml_kept(synth_root, tmp_path):
    """``--resume`` with ``--set`` values other than the run's: exit 2, one line naming
    ``OUT/config.yaml`` and each differing key; ``config.yaml`` and the checkpoint untouched.
    (That ``--max-steps`` and ``trainer.progress_bar`` may change is
    :func:`test_check_resumed_config_lists_each_differing_key`'s, and a resume that extends a
    run is ``tests/training/test_pretrain.py``'s, through the same run_resumable.)

    Catches :func:`check_resumed_config` dropped from ``train`` (the resume then succeeds and
    overwrites ``config.yaml``).
    """
    out = tmp_path / "run"
    run_train(out, base_overrides(synth_root, **{"trainer.max_steps": 2}))
    saved = (out / "config.yaml").read_bytes()
    last = out / "checkpoints" / "last.ckpt"
    refused = train_process(out, ["optim.lr=5e-4", "model.head=full"], "--resume")
    assert refused.returncode == 2, refused.stderr[-4000:]
    assert refused.stderr.splitlines()[-1] == (
        f"handuq train: error: {out / 'config.yaml'}: the resumed config differs from this "
        "run's in model.head (saved 'kinematic_tree', given 'full'), optim.lr (saved 0.001, given "
        "0.0005); resume with the saved config (only trainer.max_steps and "
        "trainer.progress_bar may change) or train into a new run folder"
    )
    assert (out / "config.yaml").read_bytes() == saved
    assert global_step(last) == 2


def test_check_resumed_config_lists_each_differing_key(tmp_path):
    """Every differing dotted key (list items by index, ``absent`` for a missing one), no error
    for ``trainer.max_steps``/``trainer.progress_bar``; without ``config.yaml`` the resumed
    checkpoint's config is the reference, and a checkpoint without one is refused.

    Catches a comparison that stops at the first difference or misses list items, and a
    resume that goes on unchecked when ``config.yaml`` is missing.
    """
    run_config = load_config(None, ["data.train.0.root=/a"])
    checkpoint = tmp_path / "last.ckpt"
    torch.save({"handuq": {"config": config_to_dict(run_config)}}, checkpoint)
    save_config(run_config, tmp_path / "config.yaml")
    longer = ["data.train.0.root=/a", "trainer.max_steps=900", "trainer.progress_bar=false"]
    check_resumed_config(load_config(None, longer), tmp_path, checkpoint)
    other = load_config(None, ["data.train.0.root=/b", "data.train.1.root=/c", "trainer.seed=3"])
    with pytest.raises(InputError) as info:
        check_resumed_config(other, tmp_path, checkpoint)
    assert info.value.path == str(tmp_path / "config.yaml")
    problem = info.value.problem
    assert "data.train.0.root (saved '/a', given '/b')" in problem
    assert "data.train.1.root (saved absent, given '/c')" in problem
    assert "trainer.seed (saved 0, given 3)" in problem
    assert "trainer.max_steps (" not in problem
    (tmp_path / "config.yaml").unlink()
    with pytest.raises(InputError, match="trainer.seed .saved 0, given 3.") as info:
        check_resumed_config(other, tmp_path, checkpoint)
    assert info.value.path == str(checkpoint)
    torch.save({"state_dict": {}}, checkpoint)
    with pytest.raises(InputError, match="holds no run config"):
        check_resumed_config(run_config, tmp_path, checkpoint)


class _NaNGradientAt(pl.Callback):
    """Makes the update of step ``step`` non-finite: one NaN gradient entry, after a finite loss
    (AdamW then writes NaN into that parameter)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_before_optimizer_step(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer: torch.optim.Optimizer
    ) -> None:
        if trainer.global_step == self.step:
            parameter = next(p for p in pl_module.parameters() if p.grad is not None)
            parameter.grad.view(-1)[0] = float("nan")


def test_non_finite_update_stops_before_any_checkpoint_holds_it(synth_root, tmp_path):
    """The update of step 3 makes a weight NaN while every loss is finite: the run raises
    :class:`NonFiniteWeightsError` naming step 3 before ``on_train_batch_end``, so the
    checkpoint of step 4 is never written, ``last.ckpt`` stays at step 2 and no checkpoint
    in the folder holds a non-finite tensor.

    Catches the weight check removed (or moved after ModelCheckpoint): ``step-000004.ckpt``
    and ``last.ckpt`` then hold NaN weights and the run stops one step later on a NaN loss.
    """
    config = load_config(None, base_overrides(synth_root), preset="tiny")
    out = tmp_path / "run"
    with pytest.raises(HandUQError) as info:
        train(config, out, callbacks=[_NaNGradientAt(3)])
    folder = out / "checkpoints"
    assert sorted(p.name for p in folder.iterdir()) == ["last.ckpt", "step-000002.ckpt"]
    assert global_step(folder / "last.ckpt") == 2
    for checkpoint in folder.iterdir():
        assert non_finite_tensors(checkpoint) == [], checkpoint
    assert isinstance(info.value, NonFiniteWeightsError)
    assert "optimiser update at step 3 (1 of " in str(info.value)
    assert "no checkpoint" in str(info.value)


def test_cli_reports_weights_that_overflow_in_one_line_with_exit_2(synth_root, tmp_path):
    """A real overflow (AdamW's decoupled decay multiplies each weight by 1 - lr x wd =
    -1e40 at the first update, with a finite loss): exit 2, one error line naming step 0,
    and no checkpoint at all, though one is due after every step.

    Catches the weight check removed: ``step-000001.ckpt`` and ``last.ckpt`` are then written
    full of infinities before the NaN loss of step 1 stops the run; and Lightning's start-up
    information (``GPU available: False, used: False`` and 3-6 more lines) before the error.
    """
    out = tmp_path / "run"
    overrides = base_overrides(
        synth_root,
        **{"optim.lr": 1e20, "optim.weight_decay": 1e20, "trainer.checkpoint_every_steps": 1},
    )
    result = train_process(out, overrides)
    assert not list(out.glob("checkpoints/*"))
    assert result.returncode == 2, result.stderr[-4000:]
    errors = result.stderr.splitlines()  # Lightning's start-up lines printed 4-7 lines first
    assert len(errors) == 1, result.stderr
    assert errors[0].startswith(
        "handuq train: error: non-finite weights after the optimiser update at step 0 ("
    )
    assert errors[0].endswith(
        "; the run stopped before saving them, so no checkpoint in the run folder holds them "
        "(too large an optim.lr?)"
    )


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.head=banana", "model.head: unknown head kind 'banana'; valid: deterministic,"),
        ("optim.lr=nan", "optim.lr must be a finite number > 0, got nan"),
        ("trainer.precision=bogus", "trainer.precision: unknown precision 'bogus'; valid: auto,"),
    ],
)
def test_cli_refuses_a_bad_config_value_before_training(tmp_path, capsys, override, message):
    """``handuq train --set KEY=BAD``: exit 2, one line naming the override and the key, and no
    run folder (nothing started).

    Catches the value checks dropped from ``_validate`` (training then starts, or fails later
    with a traceback) and an error that names neither the override nor the key.
    """
    out = tmp_path / "run"
    code = main(["train", "--preset", "tiny", "--out", str(out), "--set", override])
    assert code == 2
    assert capsys.readouterr().err.startswith(
        f"handuq train: error: override {override!r}: {message}"
    )
    assert not out.exists()


def test_a_bad_value_in_the_config_file_names_the_file(tmp_path, capsys):
    """A bad value from ``--config`` names the file; an override that fixes it wins.

    Catches errors that name an override for a value the file set, or refuse a file value
    that an override replaced.
    """
    path = tmp_path / "run.yaml"
    path.write_text("optim: {lr: .inf}\nmodel: {head: ours}\n")
    out = tmp_path / "run"
    assert (
        main(["train", "--config", str(path), "--out", str(out), "--set", "model.head=full"]) == 2
    )
    assert capsys.readouterr().err == (
        f"handuq train: error: {path}: optim.lr must be a finite number > 0, got inf\n"
    )
    assert load_config(path, ["optim.lr=1e-3"]).optim.lr == 1e-3
    assert not out.exists()


def test_a_scheduled_run_cannot_change_its_length_on_resume(tmp_path):
    """Under a cosine schedule the lr at each step depends on trainer.max_steps, so a resume
    that changed it would not continue the same run (allowing it like a constant-lr run's
    extension fails here)."""
    from handuq.errors import InputError
    from handuq.training.config import load_config, save_config
    from handuq.training.run import CONFIG_FILE, check_resumed_config

    base = ["optim.schedule=cosine", "trainer.max_steps=100"]
    save_config(load_config(None, base), tmp_path / CONFIG_FILE)
    check_resumed_config(load_config(None, base), tmp_path, tmp_path / "last.ckpt")
    with pytest.raises(InputError, match=r"trainer.max_steps \(saved 100, given 200\)"):
        check_resumed_config(
            load_config(None, [*base, "trainer.max_steps=200"]), tmp_path, tmp_path / "last.ckpt"
        )
    constant = ["trainer.max_steps=100"]
    save_config(load_config(None, constant), tmp_path / CONFIG_FILE)
    check_resumed_config(
        load_config(None, ["trainer.max_steps=200"]), tmp_path, tmp_path / "last.ckpt"
    )


@pytest.mark.parametrize(
    "content, problem",
    [
        (
            b"optim:\n  lr: 1e-5\noptim:\n  lr: 1\n",
            "not valid YAML: line 3, column 1: the key 'optim' appears twice in one mapping",
        ),
        (
            b"model: !!python/object/apply:os.system [touch PWNED]\n",
            "not valid YAML: line 1, column 8: could not determine a constructor for the tag "
            "'tag:yaml.org,2002:python/object/apply:os.system'",
        ),
        (
            b"optim: " + b"[" * 10_000 + b"]" * 10_000 + b"\n",
            "not valid YAML: line 1, column 1007: exceeded maximum nesting depth",
        ),
        (
            b"optim:\n  lr: [1e-5\n",
            "not valid YAML: line 3, column 1: did not find expected ',' or ']'",
        ),
        (b"name: r\xe9sum\xe9\n", "not UTF-8 text (byte 7)"),
        (
            b"junk: [" + b"1, " * (6 * 2**20) + b"1]\n",
            "18874378 bytes, more than the 1048576 this file may hold",
        ),
    ],
    ids=["repeated-key", "python-tag", "deep", "syntax", "not-utf8", "oversized"],
)
def test_a_config_file_that_is_not_plain_yaml_is_one_line_naming_it(
    tmp_path, capsys, content, problem
):
    """``train --config`` with a repeated key (the last one won), an object-building tag, nesting
    10,000 deep (RecursionError), a syntax error (4-8 lines), a non-UTF-8 byte (a line without
    the path) or an 18 MB file (still parsing after 60 s): exit 2, one line naming the file, no
    run folder. Catches the config read without :func:`handuq.fileio.read_yaml`."""
    path = tmp_path / "run.yaml"
    path.write_bytes(content)
    out = tmp_path / "run"
    assert main(["train", "--config", str(path), "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"handuq train: error: {path}: {problem}\n"
    assert not out.exists() and not (tmp_path / "PWNED").exists()


@pytest.mark.parametrize(
    "override, problem",
    [
        (
            "data.batch_size=100000000000000000000",
            "data.batch_size must be in [1, 2147483647], got 100000000000000000000",
        ),
        (
            "optim.betas=" + "[" * 100 + "]" * 100,
            "not valid YAML: line 1, column 33: nested more than 32 levels deep",
        ),
        (
            "loss.num_samples=1000000000",
            "loss.num_samples must be in [1, 10000], got 1000000000",
        ),
    ],
)
def test_an_override_beyond_bounds_leaves_no_run_folder(tmp_path, capsys, override, problem):
    """A batch size of 1e20 (an OverflowError after the run folder and its empty
    ``checkpoints/`` were made), an override nested too deep and a billion Monte Carlo draws
    per hand (``can't allocate memory`` after Lightning started): one line, exit 2, no folder.
    Catches the count bounds dropped from the config's ranges."""
    out = tmp_path / "run"
    assert main(["train", "--set", override, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    (line,) = err.splitlines()
    assert line.startswith(f"handuq train: error: override {override[:30]!r}"[:-1]), err
    assert line.endswith(f": {problem}"), err
    assert not out.exists()


def test_a_billion_laughs_override_is_one_short_line(tmp_path, capsys):
    """YAML aliases in one override that expand to 1e9 values: the refusal printed the expanded
    value (1.4 GB of stderr), then a MemoryError traceback, exit 1. Catches the expansion bound
    of :func:`handuq.fileio.parse_yaml` or the shortened value of the message dropped."""
    levels = ["&a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    levels += [f"&a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)]
    override = f"optim.betas=[{', '.join(levels)}]"
    out = tmp_path / "run"
    assert main(["train", "--set", override, "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("handuq train: error: override 'optim.betas=[&a0 [1, 1,")
    assert line.endswith(
        "not valid YAML: line 1, column 1: its aliases expand to 1.23e+09 values "
        "(at most 1,000,000): a billion-laughs document"
    )
    assert len(line) < 300 and not out.exists()


def test_a_folder_where_config_yaml_goes_is_refused_before_training(synth_root, tmp_path):
    """A folder at ``OUT/config.yaml``: one line naming it, exit 2, before the model is built or
    Lightning starts (its start-up lines came first), so nothing is added to the folder.
    Catches ``config.yaml`` left out of the checks at the start of
    :func:`handuq.training.run.train` (``checkpoints/`` is then made before the refusal)."""
    out = tmp_path / "run"
    taken = "config.yaml"
    (out / taken).mkdir(parents=True)
    result = train_process(out, base_overrides(synth_root))
    assert result.returncode == 2, result.stderr[-4000:]
    assert result.stderr.splitlines() == [
        f"handuq train: error: {out / taken}: is a folder; give the path of the file to write"
    ]
    assert [path.name for path in out.iterdir()] == [taken]


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_a_device_this_machine_lacks_is_one_line_and_no_folder(synth_root, tmp_path, capsys):
    """``--accelerator gpu`` without a GPU was ``unexpected MisconfigurationException`` and left
    an empty ``checkpoints/``. Catches the Trainer's construction not turned into an input
    error, or the run folder made before it."""
    out = tmp_path / "run"
    argv = ["train", "--accelerator", "gpu", "--out", str(out)]
    for override in base_overrides(synth_root):
        argv += ["--set", override]
    assert main(argv) == 2
    assert capsys.readouterr().err.splitlines() == [
        "handuq train: error: Lightning cannot train with trainer.accelerator=gpu, devices=1, "
        "num_nodes=1, strategy=auto here: No supported gpu backend found!"
    ]
    assert not out.exists()


def test_lightnings_signal_line_and_pils_bomb_warning_stay_off_stderr():
    """Catches: Lightning's ``[rank: 0] Received SIGTERM: 15`` before handuq's stop line, and
    PIL's 2-line DecompressionBombWarning during training."""
    import logging
    import warnings

    from PIL import Image

    from handuq.training.run import _quiet_lightning

    connector = logging.getLogger("lightning.pytorch.trainer.connectors.signal_connector")
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    connector.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as shown:
            warnings.simplefilter("always")
            with _quiet_lightning():
                connector.info("[rank: 0] Received SIGTERM: 15")
                warnings.warn(
                    "Image size (100000000 pixels) exceeds limit of 89478485 pixels, could be "
                    "decompression bomb DOS attack.",
                    Image.DecompressionBombWarning,
                    stacklevel=1,
                )
    finally:
        connector.removeHandler(handler)
    assert shown == [] and records == []
    assert connector.level == logging.NOTSET  # restored afterwards
