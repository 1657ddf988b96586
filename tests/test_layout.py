"""The repository's layout as the tests depend on it: no folder of tests/ is named like
a package of the project (pytest puts tests/ first on sys.path, so such a folder would
stand in for the package, and its data files would be looked for there)."""

from __future__ import annotations

import importlib
from importlib import resources
from pathlib import Path

import pytest

PACKAGES = ("controller", "sessions", "server", "web_assets")
TESTS = Path(__file__).resolve().parent


def test_no_test_folder_is_named_like_a_package() -> None:
    folders = {path.name for path in TESTS.iterdir() if path.is_dir()}
    assert not folders & set(PACKAGES), folders & set(PACKAGES)


@pytest.mark.parametrize("name", PACKAGES)
def test_each_package_finds_its_data_in_its_own_folder(name: str) -> None:
    package = importlib.import_module(name)
    assert package.__file__ is not None, f"{name} is a namespace package here"
    assert Path(str(resources.files(name))).resolve() == Path(package.__file__).resolve().parent


def test_tests_import_their_helpers_as_support() -> None:
    """tests/ is on sys.path, the repository root is not on a fresh clone's: a helper is
    `support.x`, never `tests.support.x` (it imported here, from the root, and not in CI)."""
    wrong = [f"{path.relative_to(TESTS)}:{number}"
             for path in TESTS.rglob("*.py")
             for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
             if line.startswith(("from tests.", "import tests."))]
    assert not wrong, wrong
