"""Shared fixtures.  `catalog`: an initialised Catalog on a real SQLite file in tmp_path."""

from __future__ import annotations

import pytest

from catalog.db import Catalog, init_catalog


@pytest.fixture
def catalog(tmp_path) -> Catalog:
    """A fresh catalog at tmp_path/catalog.db with its store at tmp_path/catalog.store."""
    cat = init_catalog(str(tmp_path / "catalog.db"), tmp_path / "catalog.store")
    yield cat
    cat.close()
