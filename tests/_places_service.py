"""A `helios serve` application on a free loopback port in a thread, for tests and benchmarks."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from helios_lpr.places.service import DEFAULT_MAX_BODY_BYTES, create_app
from helios_lpr.places.tokens import TokenStore


@contextmanager
def serving(db, tokens: Path, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> Iterator[str]:
    """Serve ``db`` on 127.0.0.1 (port chosen by the OS); yields the base URL."""
    import uvicorn

    app = create_app(db, TokenStore(tokens), max_body_bytes)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the test service did not start")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
