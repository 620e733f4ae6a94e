"""The configuration is read in service/ only: nothing in ahrs/, calib/ or drivers/ imports
the TOML reader or writer, the decoder the config uses, or service.config itself; the
settings dataclasses there check themselves (``__post_init__``) and know no file."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG_MODULES = {"tomllib", "tomli", "tomli_w", "msgspec", "pydantic"}


def test_only_service_reads_the_config():
    problems = []
    for package in ("ahrs", "calib", "drivers"):
        files = sorted((ROOT / package).rglob("*.py"))
        assert files, f"no files in {package}/"
        for path in files:
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else []
                for name in names:
                    if name.split(".")[0] in CONFIG_MODULES or name.startswith("service.config"):
                        problems.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not problems, "\n".join(problems)


def test_the_config_decoder_is_used_by_service_config():
    """The wall above is not empty: service/config.py is where the file is decoded."""
    text = (ROOT / "service" / "config.py").read_text()
    tree = ast.parse(text)
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert {"msgspec", "tomli_w", "tomllib"} <= imported
