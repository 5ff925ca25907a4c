"""What a regular (non-editable) install ships: every package of mbc_gcs and sim."""

from __future__ import annotations

import tomllib

from conftest import ROOT


def test_every_package_directory_is_listed_in_pyproject() -> None:
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in ("mbc_gcs", "sim") for p in (ROOT / top).rglob("__init__.py")}
    assert found == listed, f"pyproject.toml [tool.setuptools] packages: missing {sorted(found - listed)}, extra {sorted(listed - found)}"
