"""The README's Python example runs as written (it is the first thing a user copies), and its
GPU recipe loads."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_python_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README.md has no python example"
    for block in blocks:
        exec(compile(block, str(README), "exec"), {})


def test_the_readme_gpu_config_is_the_papers_recipe(tmp_path):
    """The run config the README's GPU section writes (``ours.yaml``) loads as the ``paper``
    preset on HaMeR's mix below its ``root_dir``, with the release's loss settings. Catches a
    README recipe that no longer loads or trains on other data."""
    from handuq.training.config import load_config, preset_config

    (text,) = re.findall(r"cat > ours\.yaml <<'YAML'\n(.*?)\nYAML\n", README.read_text(), re.S)
    path = tmp_path / "ours.yaml"
    path.write_text(text)
    config = load_config(path)
    paper = preset_config("paper")
    assert config.data.train == paper.data.train and config.data.mocap == paper.data.mocap
    assert config.data.root_dir == "/data/hamer_training_data"
    assert config.loss == paper.loss and config.model.head == "ours"
