"""``lazy_names``: a package's names imported on first use, and refused as Python refuses."""

import sys

import pytest

import handuq
from handuq.lazy import lazy_names


def test_a_name_is_its_modules_attribute():
    get = lazy_names("handuq", {"lookup": "registry"})
    from handuq.registry import lookup

    assert get("lookup") is lookup


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="module 'handuq' has no attribute 'nope'"):
        handuq.nope  # noqa: B018


def test_importing_the_packages_imports_no_torch():
    import subprocess

    code = "import sys, handuq, handuq.data, handuq.models; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.stdout.strip() == "False", result.stderr
