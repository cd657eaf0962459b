"""The notebooks run whole studies (each a minute or more): they belong to the slow set
(`make test PYTEST_ARGS="-m slow"`, run by CI after the default set)."""

import pytest


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        if str(item.fspath).endswith(".ipynb"):
            item.add_marker(pytest.mark.slow)
