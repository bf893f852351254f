"""Shared test helpers.

``needs_peer(missing, reason)``: a real peer of a test (Chromium, the vcan VM's packages, the shared
real capture) that is absent skips the test on a developer's machine, but fails it under CI
(``CI=true``): a green CI must have exercised every peer, not skipped it silently.
"""

import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"

# compiled DBCs are cached between processes (tcdiag.decode.dbc.cache_dir): the tests start from an
# empty cache of their own, never the developer's
if "TCDIAG_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    os.environ["TCDIAG_CACHE_DIR"] = tempfile.mkdtemp(prefix="tcdiag-test-cache-")
    atexit.register(shutil.rmtree, os.environ["TCDIAG_CACHE_DIR"], True)  # the run's own cache goes with it


def under_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def needs_peer(missing: bool, reason: str):
    if not missing:
        return lambda f: f
    if under_ci():
        return pytest.mark.peer_missing(reason=reason)
    return pytest.mark.skip(reason=reason)


def needs_shared(missing: bool, reason: str):
    """The shared real data: under CI a failure when the shared folder is there but incomplete;
    a skip only when the checkout has no shared folder beside it at all."""
    if missing and under_ci() and SHARED.exists():
        return pytest.mark.peer_missing(reason=reason)
    return pytest.mark.skipif(missing, reason=reason)


def pytest_configure(config):
    config.addinivalue_line("markers", "peer_missing(reason): a real peer the test needs is missing under CI")


def pytest_runtest_setup(item):
    m = item.get_closest_marker("peer_missing")
    if m is not None:
        pytest.fail(f"CI=true and a peer this test needs is missing: {m.kwargs.get('reason')}", pytrace=False)
