"""docker-compose.yml, deploy/env.example and deploy/nginx.conf, checked without Docker.

No container runs here, so these tests check what can be checked of the files: the
compose file against the Compose Specification's JSON schema (vendored under vendor/,
README there), every ``assistlab`` command against the real CLI parser, every variable
against the settings and docs/settings.md, a health check on every long-running
service, and the proxy's websocket, limits and forwarded headers.
"""

from __future__ import annotations

import hashlib
import re
import shlex
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from server.cli import _build_parser
from server.config import ENV_PREFIX, Settings

ROOT = Path(__file__).resolve().parents[2]
VENDOR = Path(__file__).resolve().parent / "vendor"
COMPOSE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / "deploy" / "env.example"
NGINX = ROOT / "deploy" / "nginx.conf"
SCHEMA_SHA256 = "56bab44c85c0ce8affb74474950293f37d510673283a243bcd7eeadb900fa35c"


def load_compose(path: Path = COMPOSE) -> dict[str, Any]:
    data = yaml.safe_load(path.read_text())
    assert isinstance(data, dict), f"{path} is not a mapping"
    return data


def read_env_file(path: Path = ENV_EXAMPLE) -> dict[str, str]:
    """``NAME=value`` lines of an env file, as Compose reads them (no quotes used)."""
    values = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, value = line.partition("=")
        assert sep, f"{path}:{number}: {line!r} is not NAME=value"
        assert re.fullmatch(r"[A-Z_][A-Z0-9_]*", name), f"{path}:{number}: {line!r}"
        assert name not in values, f"{path}:{number}: {name} is set twice"
        values[name] = value
    return values


def service_environment(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):  # the list form: NAME=value
        env = dict(item.partition("=")[::2] for item in env)
    return {str(k): str(v) for k, v in env.items()}


def command_argv(service: dict[str, Any]) -> list[str]:
    command = service.get("command") or []
    return shlex.split(command) if isinstance(command, str) else [str(c) for c in command]


def documented_variables() -> dict[str, str]:
    """docs/settings.md's table: each name of the "Environment variable" column, with
    the field of its row."""
    found = {}
    for line in (ROOT / "docs" / "settings.md").read_text().splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) >= 3:
            for name in re.findall(r"`([A-Z_][A-Z0-9_]*)`", cells[1]):
                found[name] = cells[0].strip("`")
    return found


# --- the compose file --------------------------------------------------------------


def test_the_vendored_schema_is_the_one_its_readme_names() -> None:
    data = (VENDOR / "compose-spec.json").read_bytes()
    assert hashlib.sha256(data).hexdigest() == SCHEMA_SHA256
    assert SCHEMA_SHA256 in (VENDOR / "README.md").read_text()
    assert (VENDOR / "LICENSE").is_file()


def schema_errors(document: dict[str, Any]) -> list[str]:
    import json

    schema = json.loads((VENDOR / "compose-spec.json").read_text())
    # the file's $schema, "http://json-schema.org/draft/2019-09/schema#", is a
    # misspelling of draft 2019-09's URI that jsonschema does not recognise: name it
    validator_class = jsonschema.Draft201909Validator
    validator_class.check_schema(schema)
    validator = validator_class(schema)
    return [
        f"{'/'.join(str(p) for p in error.absolute_path) or '(top)'}: {error.message}"
        for error in validator.iter_errors(document)
    ]


def test_the_compose_file_follows_the_compose_specification() -> None:
    errors = schema_errors(load_compose())
    assert not errors, "docker-compose.yml:\n" + "\n".join(errors)


def test_the_schema_check_catches_a_misspelt_key() -> None:
    """The schema check has teeth: a typo in a service is an error."""
    broken = load_compose()
    broken["services"]["app"]["helthcheck"] = broken["services"]["app"].pop("healthcheck")
    assert any("helthcheck" in e for e in schema_errors(broken))


def test_every_assistlab_command_parses_with_the_real_cli() -> None:
    parser, _ = _build_parser()
    ran = {}
    for name, service in load_compose()["services"].items():
        argv = command_argv(service)
        if argv[:1] != ["assistlab"]:
            continue
        try:
            args = parser.parse_args(argv[1:])
        except SystemExit as exc:  # argparse printed the reason on stderr
            pytest.fail(f"service {name}: `{shlex.join(argv)}` is not a valid command ({exc})")
        ran[name] = args
    assert set(ran) == {"migrate", "app", "trainer"}
    assert (ran["migrate"].command, ran["migrate"].action) == ("db", "upgrade")
    assert ran["app"].command == "serve"
    assert ran["app"].host == "0.0.0.0"
    assert ran["app"].workers > 1
    assert ran["trainer"].command == "trainer"
    assert not ran["trainer"].once  # a long-running trainer, not one fit


def test_every_variable_is_a_documented_setting() -> None:
    """Every ASSISTLAB_* the compose file or deploy/env.example sets is a Settings field
    and in docs/settings.md's "Environment variable" column; and the example's values
    are valid settings."""
    documented = documented_variables()
    compose = load_compose()
    names = set(read_env_file())
    for service in compose["services"].values():
        names |= set(service_environment(service))
    assert names, "no variables found"
    for name in sorted(n for n in names if n.startswith(ENV_PREFIX) or n == "DATABASE_URL"):
        assert name in documented, f"{name} is not in docs/settings.md's table"
        field = documented[name]
        assert field in Settings.model_fields, f"{name}: {field} is not a Settings field"
        if name.startswith(ENV_PREFIX):
            assert name[len(ENV_PREFIX) :].lower() == field, name
    values = {
        documented[name]: value
        for name, value in read_env_file().items()
        if name in documented and value != ""
    }
    values["env"] = "test"  # the placeholder secret is meant to be replaced
    Settings(**values)


def test_the_env_example_lists_what_the_services_need() -> None:
    env = read_env_file()
    text = ENV_EXAMPLE.read_text()
    for name in ("POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB"):
        assert name in env, name
    assert env["ASSISTLAB_SECRET_KEY"] == "change-me"  # production refuses to start
    from server.db import normalize_url

    url = normalize_url(env["DATABASE_URL"])
    assert url.get_backend_name() == "postgresql"
    assert (url.username, url.password, url.database) == (
        env["POSTGRES_USER"],
        env["POSTGRES_PASSWORD"],
        env["POSTGRES_DB"],
    ), "DATABASE_URL must name the postgres service's user, password and database"
    assert url.host == "postgres"
    # what the compose file sets itself is named in the example's header
    for service in load_compose()["services"].values():
        for name in service_environment(service):
            assert name in text, f"deploy/env.example does not mention {name}"
        if "env_file" in service:
            assert service["env_file"] == "deploy/env"


def test_every_long_running_service_has_a_health_check() -> None:
    services = load_compose()["services"]
    one_shot = set()
    for service in services.values():
        for dependency, rule in (service.get("depends_on") or {}).items():
            if rule.get("condition") == "service_completed_successfully":
                one_shot.add(dependency)
    assert one_shot == {"migrate"}
    for name, service in services.items():
        if name in one_shot:
            assert service.get("restart") == "no", f"{name} runs once: restart must be no"
            assert "healthcheck" not in service
            continue
        check = service.get("healthcheck")
        assert check, f"service {name} has no health check"
        assert check.get("test"), f"service {name} has an empty health check"
        assert not check.get("disable"), name
        assert service.get("restart") == "unless-stopped", name
    assert "pg_isready" in " ".join(services["postgres"]["healthcheck"]["test"])
    app_check = services["app"]["healthcheck"]["test"]
    assert app_check[:3] == ["CMD", "python", "-c"]  # the slim image has no curl
    compile(app_check[3], "healthcheck", "exec")
    assert "http://127.0.0.1:8000/healthz" in app_check[3]


def test_the_services_are_wired_as_documented() -> None:
    services = load_compose()["services"]
    app = services["app"]
    env = service_environment(app)
    assert env["ASSISTLAB_TRAINER"] == "off"
    assert env["ASSISTLAB_ENV"] == "production"
    assert env["FORWARDED_ALLOW_IPS"]
    assert "ports" not in app, "only the proxy may reach the app (FORWARDED_ALLOW_IPS)"
    assert app["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert service_environment(services["trainer"])["ASSISTLAB_ENV"] == "production"
    assert "ASSISTLAB_TRAINER" not in service_environment(services["trainer"])
    for name, service in services.items():
        image = service.get("image", "")
        tag = image.rpartition(":")[2]
        if name in ("postgres", "proxy"):  # others' images: a pinned version
            assert re.search(r"\d+\.\d+", tag), f"{name}: pin a version, not {image!r}"
    volumes = load_compose()["volumes"]
    assert "pgdata" in volumes
    assert "pgdata:/var/lib/postgresql/data" in services["postgres"]["volumes"]
    assert set(services["proxy"]["networks"]) & set(app["networks"])
    assert "proxy" not in services["postgres"]["networks"]


def test_the_image_installs_the_runtime_lock() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "pip install --require-hashes -r requirements/runtime.lock" in dockerfile
    assert (ROOT / "requirements" / "runtime.lock").is_file()
    assert "pip install --no-deps -e ." in dockerfile
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert "deploy/env" in ignored
    assert "*.db" in ignored


# --- the proxy ---------------------------------------------------------------------


Block = list[tuple[str, list[str], "Block | None"]]


def parse_nginx(text: str) -> Block:
    """nginx's configuration as nested ``(directive, arguments, block or None)``."""
    tokens = re.findall(r'"(?:[^"\\]|\\.)*"|\'[^\']*\'|#[^\n]*|[{};]|[^\s{};"\']+', text)
    tokens = [t.strip("\"'") if t[0] in "\"'" else t for t in tokens if not t.startswith("#")]
    position = 0

    def block() -> Block:
        nonlocal position
        items: Block = []
        words: list[str] = []
        while position < len(tokens):
            token = tokens[position]
            position += 1
            if token == ";":
                items.append((words[0], words[1:], None))
                words = []
            elif token == "{":
                inner = block()
                items.append((words[0], words[1:], inner))
                words = []
            elif token == "}":
                assert not words, f"unterminated directive {words}"
                return items
            else:
                words.append(token)
        assert not words, f"unterminated directive {words}"
        return items

    return block()


def directives(items: Block, name: str) -> list[list[str]]:
    return [args for directive, args, _ in items if directive == name]


def child(items: Block, name: str, *args: str) -> Block:
    for directive, arguments, inner in items:
        if directive == name and tuple(arguments) == args and inner is not None:
            return inner
    raise AssertionError(f"no block `{name} {' '.join(args)}`")


def tls_server(config: Block) -> Block:
    http = child(config, "http")
    for directive, _, inner in http:
        if directive == "server" and inner is not None:
            if any(a[:2] == ["443", "ssl"] for a in directives(inner, "listen")):
                return inner
    raise AssertionError("no `listen 443 ssl` server")


def seconds(value: str) -> float:
    number, unit = re.fullmatch(r"(\d+)(ms|s|m)?", value).groups()  # type: ignore[union-attr]
    return float(number) * {"ms": 0.001, "s": 1.0, "m": 60.0, None: 1.0}[unit]


def check_websocket(config: Block) -> None:
    server = tls_server(config)
    ws = child(server, "location", "/ws")
    headers = {a[0].lower(): a[1] for a in directives(ws, "proxy_set_header")}
    assert headers.get("upgrade") == "$http_upgrade", "/ws must pass the Upgrade header"
    connection = headers.get("connection")
    assert connection in ("upgrade", "$connection_upgrade"), "/ws must pass Connection"
    if connection == "$connection_upgrade":
        maps = directives(child(config, "http"), "map")
        assert ["$http_upgrade", "$connection_upgrade"] in maps, (
            "no map from $http_upgrade to $connection_upgrade"
        )
    version = directives(ws, "proxy_http_version") or directives(server, "proxy_http_version")
    assert version == [["1.1"]], "websockets need proxy_http_version 1.1"
    assert directives(ws, "proxy_pass"), "/ws is not proxied"
    read = directives(ws, "proxy_read_timeout") or directives(server, "proxy_read_timeout")
    idle = Settings.model_fields["idle_timeout_seconds"].default
    assert read, "no proxy_read_timeout for /ws"
    assert seconds(read[0][0]) > idle, (
        f"proxy_read_timeout on /ws must outlast the app's idle timeout ({idle} s)"
    )


def test_the_proxy_passes_websocket_upgrades() -> None:
    check_websocket(parse_nginx(NGINX.read_text()))


def test_the_websocket_check_fails_without_the_upgrade_header() -> None:
    text = NGINX.read_text().replace("proxy_set_header Upgrade $http_upgrade;", "")
    with pytest.raises(AssertionError, match="Upgrade"):
        check_websocket(parse_nginx(text))


def test_the_proxy_limits_and_forwarded_headers() -> None:
    config = parse_nginx(NGINX.read_text())
    http = child(config, "http")
    server = tls_server(config)
    assert directives(http, "client_max_body_size") == [["64k"]]
    for name in ("client_header_timeout", "client_body_timeout"):
        assert directives(http, name), f"no {name}"
    zones = {
        a[1].split(":")[0].removeprefix("zone="): a for a in directives(http, "limit_req_zone")
    }
    assert zones["join"][0] == "$binary_remote_addr"
    assert "rate=30r/m" in zones["join"]
    join = child(server, "location", "=", "/api/join")
    assert directives(join, "limit_req") == [["zone=join", "burst=10", "nodelay"]]
    assert directives(join, "proxy_pass")
    assert directives(http, "limit_conn_zone")
    assert directives(server, "limit_conn")
    headers = {a[0].lower(): a[1] for a in directives(server, "proxy_set_header")}
    assert headers["x-forwarded-for"] == "$remote_addr"  # replaced, never appended
    assert headers["x-forwarded-proto"] == "$scheme"
    assert directives(server, "ssl_certificate")
    upstream = child(http, "upstream", "assistlab")
    assert directives(upstream, "server")[0][0] == "app:8000"


def test_the_documented_proxy_limits_are_the_configured_ones() -> None:
    """docs/operations.md's table of the proxy's limits has each directive's value."""
    text = (ROOT / "docs" / "operations.md").read_text().split("\n## Limits\n", 1)[1]
    text = text.split("\n## ", 1)[0]
    config = NGINX.read_text()
    rows = re.findall(r"^\| `([a-z_]+)[^`]*` \| `([^`]+)` \|", text, flags=re.M)
    assert len(rows) >= 8, rows
    for directive, value in rows:
        assert re.search(rf"\b{directive}\b[^;]*{re.escape(value)}", config), (
            f"docs/operations.md says {directive} is {value}; deploy/nginx.conf does not"
        )


# --- the lock files ----------------------------------------------------------------


def lock_pins(name: str) -> dict[str, str]:
    from packaging.utils import canonicalize_name

    text = (ROOT / "requirements" / name).read_text()
    pins = re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\]+)", text, flags=re.M)
    assert pins, f"no pins in requirements/{name}"
    assert text.count("--hash=sha256:") >= len(pins), f"requirements/{name} lacks hashes"
    return {canonicalize_name(n): v for n, v in pins}


def test_the_locks_satisfy_pyproject_and_agree() -> None:
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    runtime, test = lock_pins("runtime.lock"), lock_pins("test.lock")
    for lock, requirements in (
        (runtime, project["dependencies"]),
        (
            test,
            project["dependencies"]
            + project["optional-dependencies"]["test"]
            + project["optional-dependencies"]["lint"],
        ),
        (lock_pins("build.lock"), build_requirements()),
    ):
        for line in requirements:
            requirement = Requirement(line)
            pinned = lock.get(canonicalize_name(requirement.name))
            assert pinned is not None, f"{requirement.name} is not in the lock"
            assert requirement.specifier.contains(pinned, prereleases=True), (
                f"the lock pins {requirement.name}=={pinned}, outside {requirement}"
            )
    for name, version in runtime.items():
        assert test.get(name) == version, (
            f"{name}: runtime.lock {version}, test.lock {test.get(name)}"
        )
    assert Version(runtime["starlette"]) >= Version("0.49.1")  # CVE-2025-62727


def build_requirements() -> list[str]:
    import tomllib

    requires: list[str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"][
        "requires"
    ]
    return requires


def test_ci_installs_nothing_unpinned() -> None:
    """Every `pip install` in .ci/run and the Dockerfile takes a hashed lock, or the
    package itself with neither dependencies nor an isolated build (which would fetch
    today's setuptools): a fresh machine gets the versions CI passed with."""
    for name in (".ci/run", "Dockerfile"):
        text = (ROOT / name).read_text()
        installs = re.findall(r"(?:^|&&)\s*(?:RUN\s+)?pip install ([^\n&]*)", text, flags=re.M)
        assert installs, f"{name} installs nothing?"
        for args in installs:
            hashed = "--require-hashes -r requirements/" in args
            package = "--no-deps" in args and "--no-build-isolation" in args and "-e ." in args
            assert hashed or package, f"{name}: `pip install {args.strip()}` is not pinned"
    assert "check_pinned.py" in (ROOT / ".ci/run").read_text()


def test_check_pinned_refuses_what_no_lock_names(tmp_path: Path) -> None:
    import subprocess
    import sys
    from importlib import metadata

    lock = tmp_path / "only-pytest.lock"
    lock.write_text(f"pytest=={metadata.version('pytest')} \\\n    --hash=sha256:00\n")
    run = subprocess.run(
        [sys.executable, str(ROOT / ".ci/check_pinned.py"), str(lock)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 1
    assert "no lock pins it" in run.stderr
    assert "  pytest==" not in run.stderr


# --- nginx itself, where it is installed -------------------------------------------


def nginx_binary() -> str:
    """nginx to check the configuration with: ``ASSISTLAB_TEST_NGINX`` or the one on
    PATH (Debian's package: ``apt-get install nginx``; skips without one)."""
    import os
    import shutil

    found = os.environ.get("ASSISTLAB_TEST_NGINX") or shutil.which("nginx")
    if not found:
        pytest.skip("nginx is not installed (set ASSISTLAB_TEST_NGINX to a binary)")
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (the test makes a certificate with it)")
    return found


def local_nginx_config(tmp_path: Path, nginx: str, upstream: str, http: int, https: int) -> Path:
    """deploy/nginx.conf as nginx on this machine can load it: the certificate, mime
    types, temporary files and ports under ``tmp_path``, ``upstream`` for ``app:8000``.
    Everything else (every limit, header and location) is the file itself."""
    import subprocess

    version = subprocess.run([nginx, "-v"], capture_output=True, text=True).stderr
    major_minor = tuple(int(n) for n in re.findall(r"nginx/(\d+)\.(\d+)", version)[0])
    certs = tmp_path / "certs"
    certs.mkdir()
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"]
        + ["-subj", "/CN=localhost", "-keyout", str(certs / "privkey.pem")]
        + ["-out", str(certs / "fullchain.pem")],
        check=True,
        capture_output=True,
    )
    mime = Path(nginx).resolve().parents[2] / "etc" / "nginx" / "mime.types"
    if not mime.is_file():
        mime = Path("/etc/nginx/mime.types")
    text = NGINX.read_text()
    replacements = {
        "/etc/nginx/certs/": f"{certs}/",
        "/etc/nginx/mime.types": str(mime) if mime.is_file() else str(tmp_path / "mime.types"),
        "pid /tmp/nginx.pid;": f"pid {tmp_path / 'nginx.pid'};",
        "server app:8000;": f"server {upstream};",
        "listen 80 default_server;": f"listen 127.0.0.1:{http} default_server;",
        "listen 443 ssl default_server;": f"listen 127.0.0.1:{https} ssl default_server;",
        "http {\n": "http {\n"
        + "".join(
            f"    {kind}_temp_path {tmp_path / kind};\n"
            for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
        ),
    }
    if major_minor < (1, 25):  # `http2 on;` is 1.25.1's; the image's nginx is newer
        replacements["http2 on;"] = ""
    for old, new in replacements.items():
        assert old in text, f"deploy/nginx.conf no longer has {old!r}"
        text = text.replace(old, new)
    if not mime.is_file():
        (tmp_path / "mime.types").write_text("types { text/html html; }\n")
    config = tmp_path / "nginx.conf"
    config.write_text(text)
    return config


def test_nginx_accepts_the_configuration(tmp_path: Path) -> None:
    import subprocess

    nginx = nginx_binary()
    config = local_nginx_config(tmp_path, nginx, "127.0.0.1:9", 8080, 8443)
    done = subprocess.run(
        [nginx, "-t", "-p", str(tmp_path), "-c", str(config), "-e", "/dev/stderr"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 0, done.stderr
    assert "syntax is ok" in done.stderr


def test_uvicorn_reads_forwarded_allow_ips_from_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The compose file hands the trusted proxies to uvicorn by FORWARDED_ALLOW_IPS,
    which uvicorn's Config reads when `assistlab serve` passes no value of its own."""
    from uvicorn.config import Config

    value = service_environment(load_compose()["services"]["app"])["FORWARDED_ALLOW_IPS"]
    monkeypatch.setenv("FORWARDED_ALLOW_IPS", value)
    assert Config(app="server.app:create_app", factory=True).forwarded_allow_ips == value
    monkeypatch.delenv("FORWARDED_ALLOW_IPS")
    default = Config(app="server.app:create_app", factory=True).forwarded_allow_ips
    assert value not in default, "the default would not trust nginx's container address"
