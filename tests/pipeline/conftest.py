"""The browser of the report tests: one headless Chromium for the session (tests/pipeline/browser.py)."""

import pytest

from tests.pipeline.browser import start_browser


@pytest.fixture(scope="session")
def browser():
    yield from start_browser()
