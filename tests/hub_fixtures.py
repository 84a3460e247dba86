"""Pytest plugin: a local Hub server for the whole test session, and the environment the client needs.

Load it from the root ``tests/conftest.py``::

    pytest_plugins = ["tests.hub_fixtures"]   # when tests/ is a package (tests/__init__.py exists)
    pytest_plugins = ["hub_fixtures"]         # when it is not (pytest puts tests/ on sys.path)

``huggingface_hub`` reads ``HF_ENDPOINT``, ``HF_HOME`` and friends once, when it is first imported,
and derives other constants from them (cache paths, URL templates). So this module starts the
server and sets the environment *when it is imported*, which pytest does while loading conftest.py,
before any test module (or anything a test module imports) can import ``huggingface_hub``. If the
client was imported earlier anyway, the plugin stops the run with an explanation rather than let
tests talk to the wrong endpoint.

Fixtures:
    hub_server: the session's :class:`HubServer` (session scope).
    hub: the same server, with fault knobs reset before the test and a check after it that the
        client called no route the server does not know.
    hub_repo_id: a fresh ``ORG/NAME`` repo id (not created) for the test.
    hub_token: a write token the server accepts.
"""

from __future__ import annotations

import importlib
import itertools
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator

import pytest

try:
    from .hubserver import HubServer
except ImportError:  # loaded as a top-level module (tests/ on sys.path, no tests/__init__.py)
    from hubserver import HubServer  # type: ignore[no-redef]

HUB_ORG = "sambar-test"

# Variables that would point the client at another endpoint, cache or token.
_CLEARED = (
    "HF_TOKEN",
    "HUGGING_FACE_HUB_TOKEN",
    "HF_TOKEN_PATH",
    "HF_STORED_TOKENS_PATH",
    "HF_HUB_CACHE",
    "HUGGINGFACE_HUB_CACHE",
    "HF_XET_CACHE",
    "HF_ASSETS_CACHE",
    "HF_HUB_OFFLINE",
    "HF_HUB_ENABLE_HF_TRANSFER",
    "HF_HUB_DISABLE_IMPLICIT_TOKEN",
)

_state: dict[str, object] = {}


def _bootstrap() -> HubServer:
    """Start the session server and set the client's environment (idempotent)."""
    server = _state.get("server")
    if isinstance(server, HubServer):
        return server
    hf_home = tempfile.mkdtemp(prefix="sambar-hf-home-")
    server = HubServer().start()
    for name in _CLEARED:
        os.environ.pop(name, None)
    os.environ.update(
        {
            "HF_ENDPOINT": server.url,
            "HF_HOME": hf_home,
            "HF_HUB_DISABLE_XET": "1",
            "HF_HUB_DISABLE_TELEMETRY": "1",
            "HF_HUB_DISABLE_PROGRESS_BARS": "1",
            "HF_HUB_DISABLE_SYMLINKS_WARNING": "1",
            "HF_HUB_ETAG_TIMEOUT": "5",
        }
    )
    _state.update(server=server, hf_home=hf_home, imported_early="huggingface_hub" in sys.modules)
    return server


_bootstrap()


def pytest_configure(config: pytest.Config) -> None:
    """Refuse to run when ``huggingface_hub`` was imported before the endpoint was set."""
    server = _bootstrap()
    config.addinivalue_line("markers", "hub: test talks to the local Hub server")
    _check_endpoint(server, pytest.UsageError)


def _check_endpoint(server: HubServer, error: type[Exception]) -> None:
    if "huggingface_hub" not in sys.modules:
        return
    endpoint = importlib.import_module("huggingface_hub.constants").ENDPOINT
    if endpoint != server.url:
        raise error(
            f"tests/hub_fixtures.py: huggingface_hub was imported before HF_ENDPOINT was set (its endpoint is "
            f"{endpoint}, the test server {server.url}); list the plugin in tests/conftest.py's pytest_plugins "
            "and import nothing that imports huggingface_hub at the top of conftest.py"
        )


def pytest_unconfigure(config: pytest.Config) -> None:
    """Stop the server and remove the temporary HF_HOME."""
    server = _state.pop("server", None)
    if isinstance(server, HubServer):
        server.stop()
    hf_home = _state.pop("hf_home", None)
    if isinstance(hf_home, str):
        shutil.rmtree(hf_home, ignore_errors=True)


@pytest.fixture(scope="session")
def hub_server() -> HubServer:
    """The session's local Hub server (``HF_ENDPOINT`` already points at it)."""
    server = _bootstrap()
    _check_endpoint(server, RuntimeError)
    return server


@pytest.fixture
def hub(hub_server: HubServer) -> Iterator[HubServer]:
    """The session server with fault knobs off; fails the test if the client used an unknown route."""
    hub_server.reset_faults()
    seen = len(hub_server.unknown_routes)
    yield hub_server
    hub_server.reset_faults()
    new = hub_server.unknown_routes[seen:]
    if new:
        pytest.fail(f"the client called routes tests/hubserver.py does not know: {new}")


@pytest.fixture(scope="session")
def hub_token(hub_server: HubServer) -> str:
    """A write token the local server accepts."""
    return hub_server.token


_repo_counter = itertools.count(1)


@pytest.fixture
def hub_repo_id(request: pytest.FixtureRequest) -> str:
    """A fresh, not yet created, ``sambar-test/<test name>-<n>`` repo id."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", request.node.name).strip("-.")[:60] or "repo"
    return f"{HUB_ORG}/{name}-{next(_repo_counter)}"
