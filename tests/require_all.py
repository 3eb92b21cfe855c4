"""CI sets CALVIN_REQUIRE_ALL=1 (.ci/run installs everything the tests need): there a skipped test is
a failure, so a missing ffmpeg, chromium or sample cannot turn CI green with a check left out. A
skip whose reason starts with "n/a:" is one where the check does not apply to that case. Both test
folders' conftest.py import the hook from here."""

import os

import pytest

REQUIRE_ALL = os.environ.get("CALVIN_REQUIRE_ALL") == "1"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if REQUIRE_ALL and rep.skipped and not hasattr(rep, "wasxfail"):
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        if not reason.startswith("Skipped: n/a:") and not reason.startswith("n/a:"):
            rep.outcome = "failed"
            rep.longrepr = f"skipped, but CALVIN_REQUIRE_ALL=1 requires every test to run: {reason}"
