"""deploy/nginx.conf at work, where nginx is installed: a real nginx (TLS with a
certificate made here) in front of a real ``assistlab serve``, both on loopback ports.

A game socket upgrades through it, and the limits answer as the config says: 413 for
a body over 64 KiB, 429 past the join burst. Skips without nginx (or openssl), like
the configuration check in test_compose.py; ``ASSISTLAB_TEST_NGINX`` names a binary.
"""

from __future__ import annotations

import json
import os
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx2
import pytest
from websockets.sync.client import connect

from tests.deploy.test_compose import load_compose, local_nginx_config, nginx_binary
from tests.test_serve import _free_port


def _wait(url: str, deadline: float) -> httpx2.Response:
    while True:
        try:
            return httpx2.get(url, timeout=1.0, verify=False)
        except httpx2.HTTPError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.fixture
def proxied(tmp_path: Path) -> Iterator[str]:
    """The HTTPS base URL of nginx in front of ``assistlab serve`` (the demo study).
    Also runs the compose file's health check of the app against it."""
    nginx = nginx_binary()
    app_port, http, https = _free_port(), _free_port(), _free_port()
    config = local_nginx_config(tmp_path, nginx, f"127.0.0.1:{app_port}", http, https)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ASSISTLAB_")}
    env.pop("DATABASE_URL", None)
    env["ASSISTLAB_TRAINER"] = "off"
    app = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(app_port)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    proxy = subprocess.Popen(
        [nginx, "-p", str(tmp_path), "-c", str(config), "-e", "/dev/stderr"]
        + ["-g", "daemon off;"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30
        _wait(f"http://127.0.0.1:{app_port}/healthz", deadline)
        check = load_compose()["services"]["app"]["healthcheck"]["test"]
        assert check[:3] == ["CMD", "python", "-c"]
        code = check[3].replace("127.0.0.1:8000", f"127.0.0.1:{app_port}")
        assert code != check[3]
        run = [sys.executable, "-c", code]
        assert subprocess.run(run, timeout=10).returncode == 0  # healthy
        bad = [sys.executable, "-c", code.replace("/healthz", "/nonexistent")]
        assert subprocess.run(bad, capture_output=True, timeout=10).returncode != 0
        _wait(f"http://127.0.0.1:{http}/nginx-health", deadline)
        redirect = httpx2.get(f"http://127.0.0.1:{http}/healthz", timeout=5)
        assert redirect.status_code == 301  # plain HTTP only redirects to HTTPS
        assert redirect.headers["location"].startswith("https://")
        yield f"https://127.0.0.1:{https}"
    finally:
        proxy.terminate()
        app.terminate()
        proxy.wait(timeout=10)
        app.wait(timeout=10)
        if proxy.stderr is not None:
            proxy.stderr.close()


def _join(base: str, worker: str) -> httpx2.Response:
    body = {"platform": "mturk", "worker_id": worker, "assignment_id": f"A-{worker}"}
    return httpx2.post(f"{base}/api/join", json=body, verify=False, timeout=10)


def test_through_the_proxy(proxied: str) -> None:
    health = httpx2.get(f"{proxied}/healthz", verify=False, timeout=5)
    assert health.status_code == 200
    assert health.json()["status"] == "ok"
    # a body over client_max_body_size never reaches the app
    big = httpx2.post(f"{proxied}/api/survey", content=b"x" * (65 * 1024), verify=False)
    assert big.status_code == 413

    joined = _join(proxied, "W-proxy")
    assert joined.status_code == 201, joined.text
    session = joined.json()["token"]
    headers = {"Authorization": f"Bearer {session}"}
    consent = httpx2.post(f"{proxied}/api/consent", headers=headers, verify=False, timeout=10)
    assert consent.status_code == 200

    # the game socket upgrades through nginx (TLS, then HTTP/1.1 Upgrade to the app)
    context = ssl.create_default_context()
    context.check_hostname = False
    context.verify_mode = ssl.CERT_NONE
    ws_url = proxied.replace("https://", "wss://") + "/ws"
    with connect(ws_url, ssl=context, open_timeout=10) as ws:
        hello = {"type": "hello", "token": session, "episode": None, "last_ack": -1}
        ws.send(json.dumps(hello))
        frame = json.loads(ws.recv(timeout=10))
        while frame["type"] != "state":
            frame = json.loads(ws.recv(timeout=10))
        assert frame["episode"]

    # past the join burst (10 after the first, 30 a minute) nginx answers 429 itself
    statuses = []
    bodies = []
    for n in range(14):
        r = _join(proxied, f"W-burst-{n}")
        statuses.append(r.status_code)
        bodies.append(r.text)
    limited = [b for s, b in zip(statuses, bodies, strict=True) if s == 429]
    assert limited, f"no 429 after {len(statuses) + 1} joins: {statuses}"
    assert all("nginx" in b for b in limited), "the 429 came from the app, not nginx"
    assert statuses[:8] == [201] * 8, statuses  # the burst itself passes
