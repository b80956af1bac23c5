"""A small WebDriver BiDi client for Debian's Firefox (tests/browser/test_firefox.py).

Playwright 1.65 can drive a stock Firefox over BiDi (``p.firefox.launch(channel=
"moz-firefox", executable_path=...)``), but every new browser context sends
``emulation.setMediaFeaturesOverride``, which Firefox 153 ESR does not implement
("unknown command"): no page can be opened. So this module speaks BiDi itself, over
the websocket Firefox opens with ``--remote-debugging-port``, with only what the tests
need: a headless Firefox on a fresh profile that cannot reach anything but loopback
(``launch``), one tab per isolated user context (``Firefox.new_tab``), and on the tab
the subset of Playwright's ``Page`` that tests/browser/test_flow.py's helpers call
(``evaluate``, ``eval_on_selector``, ``wait_for_function``, ``wait_for_selector``,
``inner_text``, ``check``, ``fill``, ``click``, ``keyboard.press``) plus ``goto``,
``reload``, ``route``, ``request_body`` and ``screenshot``.

One thread does everything: a command is sent and messages are read until its answer
comes; events read meanwhile go to their handlers at once (a route handler answers a
blocked request without waiting, so a page waiting for it cannot stall the reader).
Every wait is bounded.
"""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

from websockets.sync.client import ClientConnection, connect

__all__ = ["BiDiError", "Firefox", "NetworkTrap", "Route", "Tab", "launch"]

# WebDriver's key values for the keys the tests press (Playwright's names)
KEYS = {
    "Enter": "\ue007",
    "Tab": "\ue004",
    "Space": " ",
    "Backspace": "\ue003",
    "Escape": "\ue00c",
    "ArrowLeft": "\ue012",
    "ArrowUp": "\ue013",
    "ArrowRight": "\ue014",
    "ArrowDown": "\ue015",
}

LISTENING = re.compile(r"WebDriver BiDi listening on (ws://\S+)")


class BiDiError(RuntimeError):
    """A BiDi command failed, or the page's script threw."""


def quiet_prefs(trap_port: int) -> dict[str, Any]:
    """Profile preferences that keep Firefox off the network, and quiet.

    Every connection not to loopback goes to ``trap_port`` on 127.0.0.1 as its proxy
    (a ``NetworkTrap`` that records and refuses it); on top of that the services that
    would call home are switched off: updates, telemetry and data reporting, the
    captive-portal and connectivity checks, Safe Browsing, Remote Settings and Nimbus,
    Normandy, add-on and plugin updates, DNS over HTTPS, prefetching, push, geolocation,
    the new-tab page and the first-run pages.
    """
    trap = f"http://127.0.0.1:{trap_port}"
    return {
        # the net under everything below: non-loopback traffic goes to the trap
        "network.proxy.type": 1,
        "network.proxy.http": "127.0.0.1",
        "network.proxy.http_port": trap_port,
        "network.proxy.ssl": "127.0.0.1",
        "network.proxy.ssl_port": trap_port,
        "network.proxy.no_proxies_on": "localhost, 127.0.0.1",
        "network.proxy.allow_hijacking_localhost": False,
        "network.proxy.socks_remote_dns": True,
        "network.trr.mode": 5,
        "network.dns.disablePrefetch": True,
        "network.dns.disableIPv6": True,
        "network.prefetch-next": False,
        "network.predictor.enabled": False,
        "network.http.speculative-parallel-limit": 0,
        "network.captive-portal-service.enabled": False,
        "network.connectivity-service.enabled": False,
        "captivedetect.canonicalURL": "",
        # updates, studies, remote settings
        "app.update.auto": False,
        "app.update.checkInstallTime": False,
        "app.update.disabledForTesting": True,
        "app.normandy.enabled": False,
        "app.normandy.api_url": "",
        "app.shield.optoutstudies.enabled": False,
        "messaging-system.rsexperimentloader.enabled": False,
        "nimbus.rollouts.enabled": False,
        # honoured by a release build only with MOZ_DISABLE_NONLOCAL_CONNECTIONS=1 (launch)
        "services.settings.server": "data:,#remote-settings-dummy/v1",
        "extensions.update.enabled": False,
        "extensions.update.autoUpdateDefault": False,
        "extensions.systemAddon.update.enabled": False,
        "extensions.getAddons.cache.enabled": False,
        "extensions.blocklist.enabled": False,
        "extensions.webservice.discoverURL": trap,
        "extensions.installDistroAddons": False,
        "media.gmp-manager.updateEnabled": False,
        "media.gmp-manager.url": trap,
        "media.gmp-gmpopenh264.enabled": False,
        "media.gmp-widevinecdm.enabled": False,
        "browser.search.update": False,
        "browser.region.update.enabled": False,
        "browser.region.network.url": "",
        # telemetry and data reporting
        "datareporting.healthreport.uploadEnabled": False,
        "datareporting.policy.dataSubmissionEnabled": False,
        "datareporting.policy.dataSubmissionPolicyBypassNotification": True,
        "datareporting.usage.uploadEnabled": False,
        "toolkit.telemetry.enabled": False,
        "toolkit.telemetry.unified": False,
        "toolkit.telemetry.archive.enabled": False,
        "toolkit.telemetry.server": trap,
        "toolkit.telemetry.newProfilePing.enabled": False,
        "toolkit.telemetry.shutdownPingSender.enabled": False,
        "toolkit.telemetry.firstShutdownPing.enabled": False,
        "toolkit.telemetry.updatePing.enabled": False,
        "toolkit.telemetry.bhrPing.enabled": False,
        "browser.ping-centre.telemetry": False,
        "browser.newtabpage.activity-stream.telemetry": False,
        "browser.newtabpage.activity-stream.feeds.telemetry": False,
        # Safe Browsing, tracking-protection lists, certificate checks
        "browser.safebrowsing.malware.enabled": False,
        "browser.safebrowsing.phishing.enabled": False,
        "browser.safebrowsing.downloads.enabled": False,
        "browser.safebrowsing.downloads.remote.enabled": False,
        "browser.safebrowsing.blockedURIs.enabled": False,
        "browser.safebrowsing.update.enabled": False,
        "browser.safebrowsing.provider.google4.updateURL": "",
        "browser.safebrowsing.provider.mozilla.updateURL": "",
        "privacy.trackingprotection.enabled": False,
        "security.OCSP.enabled": 0,
        "security.remote_settings.crlite_filters.enabled": False,
        "security.remote_settings.intermediates.enabled": False,
        "security.certerrors.mitm.priming.enabled": False,
        # push, geolocation, accounts, translations, suggestions
        "dom.push.connection.enabled": False,
        "dom.push.serverURL": "",
        "geo.enabled": False,
        "geo.provider.network.url": "",
        "identity.fxaccounts.enabled": False,
        "browser.translations.enable": False,
        "browser.ml.enable": False,
        "browser.urlbar.suggest.searches": False,
        "browser.search.suggest.enabled": False,
        "browser.discovery.enabled": False,
        # first run, start page, new tab
        "browser.startup.page": 0,
        "browser.startup.homepage": "about:blank",
        "browser.startup.homepage_override.mstone": "ignore",
        "startup.homepage_welcome_url": "about:blank",
        "startup.homepage_welcome_url.additional": "",
        "browser.aboutwelcome.enabled": False,
        "browser.shell.checkDefaultBrowser": False,
        "browser.newtabpage.enabled": False,
        "browser.newtabpage.activity-stream.feeds.section.topstories": False,
        "browser.newtabpage.activity-stream.feeds.topsites": False,
        "browser.newtabpage.activity-stream.showSponsored": False,
        "browser.newtabpage.activity-stream.showSponsoredTopSites": False,
        "browser.topsites.contile.enabled": False,
        "browser.sessionstore.resume_from_crash": False,
        "toolkit.startup.max_resumed_crashes": -1,
        # a test page: focused although headless, plain http, no stray dialogs
        "focusmanager.testmode": True,
        "dom.security.https_first": False,
        "dom.security.https_only_mode": False,
        "dom.disable_beforeunload": True,
        "signon.rememberSignons": False,
        "browser.chrome.site_icons": False,  # no /favicon.ico fetched from other hosts
    }


class NetworkTrap:
    """A listening socket on 127.0.0.1 used as Firefox's proxy: every connection
    Firefox tries to anything but loopback arrives here, is recorded (its first
    request line, e.g. ``CONNECT example.org:443 HTTP/1.1``) and closed."""

    def __init__(self) -> None:
        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(16)
        self._sock.settimeout(0.2)
        self.port = int(self._sock.getsockname()[1])
        self.hits: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="bidi-trap", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, OSError):
                continue
            with conn:
                conn.settimeout(1.0)
                try:
                    head = conn.recv(4096).decode("latin-1")
                except OSError:
                    head = ""
                self.hits.append(head.split("\r\n", 1)[0] or "(no request line)")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._sock.close()


class Session:
    """The BiDi session on one websocket: commands, their answers and events."""

    def __init__(self, ws: ClientConnection) -> None:
        self._ws = ws
        self._next_id = 0
        self._answers: dict[int, dict[str, Any]] = {}
        self._handlers: dict[str, list[Callable[[dict[str, Any]], None]]] = {}
        self.unanswered: set[int] = set()  # ids sent with ``send`` and not yet answered
        self.failures: list[str] = []  # errors of commands sent with ``send``

    def on(self, event: str, handler: Callable[[dict[str, Any]], None]) -> None:
        self._handlers.setdefault(event, []).append(handler)

    def send(self, method: str, params: dict[str, Any] | None = None) -> int:
        """Send a command without waiting for its answer; an error lands in ``failures``."""
        self._next_id += 1
        self._ws.send(json.dumps({"id": self._next_id, "method": method, "params": params or {}}))
        self.unanswered.add(self._next_id)
        return self._next_id

    def command(
        self, method: str, params: dict[str, Any] | None = None, timeout: float = 15.0
    ) -> dict[str, Any]:
        """Send a command and return its result, handling the events read meanwhile."""
        cid = self.send(method, params)
        self.unanswered.discard(cid)
        deadline = time.monotonic() + timeout
        while cid not in self._answers:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"BiDi {method} got no answer within {timeout} s")
            self._read(left)
        answer = self._answers.pop(cid)
        if answer.get("type") == "error":
            raise BiDiError(f"{method}: {answer.get('error')}: {answer.get('message')}")
        result: dict[str, Any] = answer.get("result", {})
        return result

    def pump(self, seconds: float) -> None:
        """Read and handle messages for ``seconds``."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            self._read(left)

    def _read(self, timeout: float) -> None:
        try:
            raw = self._ws.recv(timeout=timeout)
        except TimeoutError:
            return
        msg = json.loads(raw)
        if "id" in msg and msg.get("type") in ("success", "error"):
            if msg["id"] in self.unanswered:
                self.unanswered.discard(msg["id"])
                if msg["type"] == "error":
                    self.failures.append(f"{msg.get('error')}: {msg.get('message')}")
            else:
                self._answers[msg["id"]] = msg
            return
        for handler in self._handlers.get(msg.get("method", ""), []):
            handler(msg.get("params", {}))


class Route:
    """A request blocked by ``Tab.route``; answer it with ``fulfill`` or ``abort``."""

    def __init__(self, session: Session, params: dict[str, Any]) -> None:
        self._session = session
        self.request: dict[str, Any] = params["request"]
        self.url: str = self.request["url"]
        self.method: str = self.request["method"]
        self.headers = {h["name"].lower(): h["value"].get("value") for h in self.request["headers"]}

    def fulfill(self, status: int, content_type: str, body: str) -> None:
        self._session.send(
            "network.provideResponse",
            {
                "request": self.request["request"],
                "statusCode": status,
                "reasonPhrase": "OK" if status == 200 else "Response",
                "headers": [
                    {"name": "Content-Type", "value": {"type": "string", "value": content_type}}
                ],
                "body": {"type": "string", "value": body},
            },
        )

    def abort(self) -> None:
        self._session.send("network.failRequest", {"request": self.request["request"]})


class Keyboard:
    """``keyboard.press`` as in Playwright; ``pressed`` lists every key pressed."""

    def __init__(self, tab: Tab) -> None:
        self._tab = tab
        self.pressed: list[str] = []

    def press(self, key: str) -> None:
        value = KEYS.get(key, key)
        if len(value) != 1:
            raise ValueError(f"no WebDriver key value for {key!r}")
        self._tab.perform([{"type": "keyDown", "value": value}, {"type": "keyUp", "value": value}])
        self.pressed.append(key)

    def type(self, text: str) -> None:
        actions = []
        for ch in text:
            actions += [{"type": "keyDown", "value": ch}, {"type": "keyUp", "value": ch}]
        self._tab.perform(actions)


class Tab:
    """A top-level browsing context, with the subset of Playwright's ``Page`` the tests use.

    Functions and expressions are JavaScript source, as in Playwright: a function is
    called with ``arg`` (JSON-serialisable), and a result comes back through JSON.
    """

    def __init__(self, session: Session, context: str, timeout: float = 15.0) -> None:
        self.session = session
        self.context = context
        self.timeout = timeout
        self.keyboard = Keyboard(self)
        self.requests: list[str] = []  # the URL of every request the tab made
        self.log: list[dict[str, Any]] = []  # console messages and uncaught errors
        self._routes: list[tuple[re.Pattern[str], Callable[[Route], None]]] = []
        self._collector = ""

    # --- the session's events, for this tab -------------------------------------------

    def on_log(self, params: dict[str, Any]) -> None:
        if params.get("source", {}).get("context") == self.context:
            self.log.append(params)

    def on_request(self, params: dict[str, Any]) -> None:
        if params.get("context") != self.context:
            return
        url = params["request"]["url"]
        if not params.get("redirectCount"):
            self.requests.append(url)
        if not params.get("isBlocked"):
            return
        route = Route(self.session, params)
        for pattern, handler in self._routes:
            if pattern.fullmatch(url):
                handler(route)
                return
        route.abort()  # blocked by an intercept of another tab's pattern: never sent

    def errors(self) -> list[str]:
        """Console errors and warnings, and uncaught script errors."""
        out = []
        for entry in self.log:
            if entry.get("level") in ("error", "warn") or entry.get("type") == "javascript":
                out.append(f"{entry.get('type')} {entry.get('level')}: {entry.get('text')}")
        return out

    # --- the page ---------------------------------------------------------------------

    def goto(self, url: str) -> None:
        self.session.command(
            "browsingContext.navigate",
            {"context": self.context, "url": url, "wait": "complete"},
            timeout=self.timeout,
        )

    def route(self, url_regex: str, host: str, handler: Callable[[Route], None]) -> None:
        """Block every https request to ``host`` before it is sent; ``handler`` answers
        those whose URL fully matches ``url_regex`` (any other is failed)."""
        self._routes.append((re.compile(url_regex), handler))
        self.session.command(
            "network.addIntercept",
            {
                "phases": ["beforeRequestSent"],
                "contexts": [self.context],
                "urlPatterns": [{"type": "pattern", "protocol": "https", "hostname": host}],
            },
        )

    def collect_request_bodies(self) -> None:
        """From now on keep the body of every request the tab sends (``request_body``)."""
        self._collector = self.session.command(
            "network.addDataCollector",
            {"dataTypes": ["request"], "maxEncodedDataSize": 1 << 20, "contexts": [self.context]},
        )["collector"]

    def request_body(self, route: Route) -> str:
        """The body the page sent with ``route``'s request (after ``collect_request_bodies``)."""
        data = self.session.command(
            "network.getData",
            {
                "dataType": "request",
                "request": route.request["request"],
                "collector": self._collector,
            },
            timeout=self.timeout,
        )["bytes"]
        if data["type"] == "base64":
            return base64.b64decode(data["value"]).decode()
        value: str = data["value"]
        return value

    def reload(self) -> None:
        self.session.command(
            "browsingContext.reload",
            {"context": self.context, "wait": "complete"},
            timeout=self.timeout,
        )

    def evaluate(self, source: str, arg: Any = None) -> Any:
        expression = (
            "(async () => { const v = (" + source + "); "
            "const r = await (typeof v === 'function' ? v(" + json.dumps(arg) + ") : v); "
            "return JSON.stringify(r === undefined ? null : r); })()"
        )
        result = self.session.command(
            "script.evaluate",
            {
                "expression": expression,
                "target": {"context": self.context},
                "awaitPromise": True,
                "resultOwnership": "none",
                "userActivation": False,
            },
            timeout=self.timeout,
        )
        if result.get("type") == "exception":
            details = result.get("exceptionDetails", {})
            raise BiDiError(f"the page threw: {details.get('text')} in {source!r}")
        return json.loads(result["result"]["value"])

    def eval_on_selector(self, selector: str, source: str, arg: Any = None) -> Any:
        call = (
            f"() => ({source})(document.querySelector({json.dumps(selector)}), {json.dumps(arg)})"
        )
        return self.evaluate(call)

    def wait_for_function(self, source: str, arg: Any = None, timeout: float | None = None) -> Any:
        """Poll ``source`` until it is truthy; a throw (a page in the middle of a
        navigation) counts as not yet. TimeoutError after ``timeout`` seconds."""
        limit = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        last: Any = None
        while True:
            try:
                last = self.evaluate(source, arg)
                if last:
                    return last
            except BiDiError as exc:
                last = exc
            if time.monotonic() > deadline:
                raise TimeoutError(f"waited {limit} s for {source!r} (arg {arg!r}): {last!r}")
            self.session.pump(0.03)

    def wait_for_selector(self, selector: str, timeout: float | None = None) -> None:
        """Wait until ``selector`` matches a rendered element (as Playwright's ``visible``)."""
        self.wait_for_function(
            "s => { const e = document.querySelector(s);"
            " return !!e && e.getClientRects().length > 0 }",
            arg=selector,
            timeout=timeout,
        )

    def inner_text(self, selector: str) -> str:
        text: str = self.eval_on_selector(selector, "e => e.innerText")
        return text

    def perform(self, key_actions: list[dict[str, Any]]) -> None:
        self.session.command(
            "input.performActions",
            {
                "context": self.context,
                "actions": [{"type": "key", "id": "keyboard", "actions": key_actions}],
            },
            timeout=self.timeout,
        )

    def click(self, selector: str) -> None:
        """A real mouse click (trusted events) at the centre of ``selector``."""
        self.wait_for_selector(selector)
        x, y = self.eval_on_selector(
            selector,
            "e => { e.scrollIntoView({block: 'center'}); const r = e.getBoundingClientRect();"
            " return [Math.round(r.x + r.width / 2), Math.round(r.y + r.height / 2)] }",
        )
        self.session.command(
            "input.performActions",
            {
                "context": self.context,
                "actions": [
                    {
                        "type": "pointer",
                        "id": "mouse",
                        "parameters": {"pointerType": "mouse"},
                        "actions": [
                            {"type": "pointerMove", "x": x, "y": y, "origin": "viewport"},
                            {"type": "pointerDown", "button": 0},
                            {"type": "pointerUp", "button": 0},
                        ],
                    }
                ],
            },
            timeout=self.timeout,
        )

    def check(self, selector: str) -> None:
        """Click a checkbox or radio button; fails unless it ends up checked."""
        self.click(selector)
        if not self.eval_on_selector(selector, "e => e.checked"):
            raise BiDiError(f"{selector} is not checked after a click")

    def fill(self, selector: str, text: str) -> None:
        """Empty a text field and type ``text`` into it, key by key."""
        self.eval_on_selector(selector, "e => { e.focus(); e.select(); }")
        self.keyboard.press("Backspace")
        self.keyboard.type(text)
        if self.eval_on_selector(selector, "e => e.value") != text:
            raise BiDiError(f"{selector} does not hold {text!r} after typing it")

    def screenshot(self, path: Path) -> bytes:
        result = self.session.command(
            "browsingContext.captureScreenshot", {"context": self.context}, timeout=self.timeout
        )
        png = base64.b64decode(result["data"])
        path.write_bytes(png)
        return png


class Firefox:
    """A running Firefox and its BiDi session (made by ``launch``)."""

    def __init__(self, proc: subprocess.Popen[bytes], session: Session, stderr: list[str]):
        self.proc = proc
        self.session = session
        self.stderr = stderr
        self.version = ""
        self._tabs: list[Tab] = []
        session.on("log.entryAdded", self._each_tab("on_log"))
        session.on("network.beforeRequestSent", self._each_tab("on_request"))

    def _each_tab(self, method: str) -> Callable[[dict[str, Any]], None]:
        def handler(params: dict[str, Any]) -> None:
            for tab in self._tabs:
                getattr(tab, method)(params)

        return handler

    @contextmanager
    def new_tab(self, width: int = 1000, height: int = 900, timeout: float = 15.0) -> Iterator[Tab]:
        """A tab in a fresh user context (its own cookies and storage), closed after."""
        user_context = self.session.command("browser.createUserContext")["userContext"]
        try:
            created = self.session.command(
                "browsingContext.create", {"type": "tab", "userContext": user_context}
            )
            tab = Tab(self.session, created["context"], timeout=timeout)
            self._tabs.append(tab)
            self.session.command(
                "browsingContext.setViewport",
                {"context": tab.context, "viewport": {"width": width, "height": height}},
            )
            try:
                yield tab
            finally:
                self._tabs.remove(tab)
        finally:
            self.session.command("browser.removeUserContext", {"userContext": user_context})


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Terminate Firefox, then kill it and its own process group (its content processes)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the group start_new_session gave it
    except (ProcessLookupError, PermissionError):
        pass


@contextmanager
def launch(
    executable: str, profile: Path, prefs: dict[str, Any], timeout: float = 30.0
) -> Iterator[Firefox]:
    """Start ``executable`` headless on a fresh profile in ``profile`` with ``prefs``,
    open a BiDi session, and stop the browser (kill if need be) when the block ends."""
    profile.mkdir(parents=True, exist_ok=True)
    (profile / "user.js").write_text(
        "".join(f"user_pref({json.dumps(k)}, {json.dumps(v)});\n" for k, v in prefs.items())
    )
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.lower().endswith("_proxy") and not k.startswith(("MOZ_", "SNAP"))
    }
    env.update(
        HOME=str(profile),  # nothing of the real home: ~/.mozilla, ~/.cache
        MOZ_HEADLESS="1",
        # Firefox's own test switch: refuse any non-loopback connection (the proxy trap
        # is loopback: it still sees them) and honour services.settings.server
        MOZ_DISABLE_NONLOCAL_CONNECTIONS="1",
        MOZ_CRASHREPORTER_DISABLE="1",
        MOZ_DISABLE_AUTO_SAFE_MODE="1",
        MOZ_DISABLE_SAFE_MODE_KEY="1",
    )
    cmd = [
        executable,
        "--headless",
        "--no-remote",
        "--remote-debugging-port=0",
        "-profile",
        str(profile),
    ]
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
        start_new_session=True,
    )
    stderr: list[str] = []
    found: list[str] = []
    listening = threading.Event()

    def read_stderr() -> None:
        assert proc.stderr is not None
        for raw in proc.stderr:
            line = raw.decode(errors="replace").rstrip()
            stderr.append(line)
            if (m := LISTENING.search(line)) and not found:
                found.append(m.group(1))
                listening.set()
        listening.set()  # the stream ended: Firefox exited

    reader = threading.Thread(target=read_stderr, name="firefox-stderr", daemon=True)
    reader.start()
    try:
        if not listening.wait(timeout) or not found:
            code = proc.poll()
            why = f"exited with code {code}" if code is not None else f"within {timeout} s"
            tail = "\n".join(stderr[-30:])
            raise RuntimeError(f"{executable} did not start WebDriver BiDi ({why}):\n{tail}")
        with ExitStack() as stack:
            ws = stack.enter_context(
                connect(f"{found[0]}/session", proxy=None, open_timeout=timeout, max_size=None)
            )
            session = Session(ws)
            caps = session.command("session.new", {"capabilities": {}}, timeout=timeout)
            browser = Firefox(proc, session, stderr)
            browser.version = caps.get("capabilities", {}).get("browserVersion", "")
            session.command(
                "session.subscribe", {"events": ["log.entryAdded", "network.beforeRequestSent"]}
            )
            try:
                yield browser
            finally:
                try:
                    session.command("browser.close", timeout=5)
                except Exception:  # closing anyway: killed below if need be
                    pass
    finally:
        _stop(proc)
        reader.join(timeout=5)
        if proc.stderr is not None:
            proc.stderr.close()
