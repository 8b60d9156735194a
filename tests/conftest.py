"""Shared fixtures: the test cell plugin installed through a real entry point, toy videos."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support import CELLFAKES, install_entry_point


@pytest.fixture(scope="session")
def testcell_site(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Paths to put on sys.path / PYTHONPATH so the test cell plugin is installed."""
    site = install_entry_point(
        tmp_path_factory.mktemp("site"), "mlmd-testcell", {"testcell": "mlmd_testcell"}
    )
    return [site, CELLFAKES]


@pytest.fixture
def with_testcell(testcell_site: list[Path], monkeypatch: pytest.MonkeyPatch) -> None:
    for path in reversed(testcell_site):
        monkeypatch.syspath_prepend(str(path))
    for var in ("MLMD_TEST_SLEEP", "MLMD_TEST_FAIL", "MLMD_TEST_CONFIDENCE"):
        monkeypatch.delenv(var, raising=False)


@pytest.fixture(scope="session")
def toy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six toy videos of each video type (``mlmd_plugins.vcm.toy``), 48 px: read only."""
    from mlmd_plugins.vcm.toy import write_toy_dataset

    return write_toy_dataset(tmp_path_factory.mktemp("toy"), 6, size=48)
