"""The package's optional C extensions in tests (``ahrs._kernel``, ``service._cdr``)."""

from __future__ import annotations

import importlib
import shutil
import sysconfig

import pytest


def compiled_or_skip(module: str, instead: str):
    """The extension ``module``; a failure where a C compiler exists but it was not built
    (the install should have built it), a skip on a machine without one, where ``instead``
    (what runs then) is said."""
    try:
        return importlib.import_module(module)
    except ImportError:
        cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
        if shutil.which(cc):
            pytest.fail(f"{module} is not built although {cc} exists: reinstall (pip install -e .)")
        pytest.skip(f"no C compiler: {instead} is in use")
