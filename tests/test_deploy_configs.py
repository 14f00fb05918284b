"""Every configuration in ``deploy/`` loads in zenoh and starts, on loopback.

Routers run as ``afcbench router --zenoh-config deploy/...`` processes (and under ``zenohd``
too when one is installed); clients open real sessions with the role files as shipped,
``--connect`` pointing at the test's port. The security profiles are checked for what they
promise: TLS everywhere, no session without a valid certificate or password, and each role
putting only its keys (a refused put is dropped at the router, silently for the client).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from afcbench.cli import main
from afcbench.errors import TransportError
from afcbench.keys import Key, key_expr
from afcbench.lab import LabError, Role, load_lab, plan_host
from afcbench.link.zenoh import declare_alive, list_alive
from afcbench.zenoh_config import (
    Mode,
    config_value,
    endpoints_of,
    make_config,
    open_session,
)
from tests.bench_helpers import Processes, free_port, wait_for_port, wait_until

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
SECURE = DEPLOY / "secure"
CONFIGS = sorted(DEPLOY.rglob("*.json5"))
ROLES = ("emulator", "controller", "dashboard", "recorder", "observer")
ALLOWED_PUTS: dict[str, frozenset[Key]] = {
    "emulator": frozenset({Key.STATE, Key.STATS}),
    "controller": frozenset({Key.COMMAND, Key.TELEMETRY, Key.STATS}),
    "dashboard": frozenset({Key.FRICTION, Key.PARAMS, Key.REFERENCE}),
    "recorder": frozenset(),
    "observer": frozenset(),
}
"""What the issue asks of the access control: who may put which key (everyone subscribes)."""


def _zenohd() -> str | None:
    return os.environ.get("AFCBENCH_ZENOHD") or shutil.which("zenohd")


@pytest.fixture(params=[
    "afcbench",
    pytest.param("zenohd", marks=pytest.mark.skipif(
        _zenohd() is None, reason="zenohd is not installed (cargo install --locked zenohd@1.10.2, "
        "or AFCBENCH_ZENOHD=/path/to/zenohd)")),
])
def router_kind(request: pytest.FixtureRequest) -> str:
    """Which router runs the router configs: ``afcbench router`` or the Rust ``zenohd``."""
    return str(request.param)


@pytest.fixture()
def procs(tmp_path: Path) -> Iterator[Processes]:
    logs = tmp_path / "logs"
    logs.mkdir()
    processes = Processes(logs)
    yield processes
    processes.stop_all()


@pytest.fixture()
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The working directory of every process here (the configs' relative paths start there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _make_certs(out: Path, *extra: str) -> None:
    subprocess.run(["bash", str(SECURE / "make-certs.sh"), *extra, str(out)], check=True, capture_output=True)


class _Foreign:
    """A process that is not ``afcbench`` (zenohd), stopped with the test's other processes."""

    def __init__(self, argv: list[str], *, log: Path) -> None:
        with log.open("wb") as out:
            self.process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)
        self.name = Path(argv[0]).name

    @property
    def pid(self) -> int:
        return self.process.pid

    def stop(self) -> int:
        return _stop(self.process)


def _router(procs: Processes, config: Path, scheme: str, kind: str = "afcbench") -> str:
    port = free_port()
    endpoint = f"{scheme}/127.0.0.1:{port}"
    if kind == "zenohd":
        procs.started.append(_Foreign([str(_zenohd()), "-c", str(config), "-l", endpoint],  # type: ignore[arg-type]
                                      log=procs.log_dir / f"zenohd-{port}.log"))
    else:
        procs.start(f"router-{port}", "router", "--zenoh-config", str(config), "--listen", endpoint)
    wait_for_port(port)
    return endpoint


def _client(config: Path, endpoint: str) -> zenoh.Session:
    return open_session(make_config(mode=Mode.CLIENT, config_file=config, connect=[endpoint]))


# -- every file --------------------------------------------------------------------------


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: str(p.relative_to(DEPLOY)))
def test_every_zenoh_config_loads_closed_by_default(path: Path) -> None:
    config = zenoh.Config.from_file(str(path))  # unknown keys or values fail here
    assert config_value(config, "scouting/multicast/enabled") is False
    assert config_value(config, "scouting/gossip/enabled") is False
    assert config_value(config, "timestamping/enabled") is True
    expected_mode = "router" if path.name == "router.json5" else "client"
    assert config_value(config, "mode") == expected_mode
    for endpoint in endpoints_of(config, "listen") + endpoints_of(config, "connect"):
        assert re.fullmatch(r"(tcp|tls)/127\.0\.0\.1:7447", endpoint), f"{path}: {endpoint} is not loopback"
    if SECURE in path.parents:
        assert config_value(config, "transport/link/protocols") == ["tls"]
        assert config_value(config, "transport/link/tls/root_ca_certificate") == "certs/ca.pem"
        if expected_mode == "client":
            assert config_value(config, "transport/link/tls/verify_name_on_connect") is True


def test_the_two_secure_routers_grant_the_same_rights() -> None:
    def acl(profile: str) -> dict:
        return json.loads(zenoh.Config.from_file(str(SECURE / profile / "router.json5")).get_json("access_control"))

    mtls, usrpwd = acl("mtls"), acl("usrpwd")
    assert mtls["enabled"] and usrpwd["enabled"] and mtls["default_permission"] == usrpwd["default_permission"] == "deny"
    # mtls has one more rule and subject: the link between routers (CN router).
    assert [r for r in mtls["rules"] if r["id"] != "router-link"] == usrpwd["rules"]
    assert [p for p in mtls["policies"] if p["id"] != "routers"] == usrpwd["policies"]
    names = {s["id"]: s.get("cert_common_names") for s in mtls["subjects"]}
    users = {s["id"]: s.get("usernames") for s in usrpwd["subjects"]}
    assert names.pop("router") == ["router"] and names == users


def test_no_secret_is_in_the_repository() -> None:
    listed = subprocess.run(["git", "ls-files", "--others", "--cached", "--exclude-standard", "deploy"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    assert not [f for f in listed if f.endswith((".key", ".pem", "users.txt", ".srl"))], listed
    for template in (SECURE / "usrpwd").glob("*.json5"):
        if template.name != "router.json5":
            assert '"@password@"' in template.read_text(), template


# -- make-certs.sh / make-users.sh -------------------------------------------------------


def test_make_certs_makes_a_ca_and_one_certificate_per_role(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    _make_certs(out, "--router-host", "10.213.9.1", "--router-host", "router.lab.example")
    for role in ("router", *ROLES):
        key = out / f"{role}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
        text = subprocess.run(["openssl", "x509", "-in", str(out / f"{role}.pem"), "-noout", "-subject", "-ext",
                               "subjectAltName,extendedKeyUsage,basicConstraints"],
                              capture_output=True, text=True, check=True).stdout
        assert f"CN = {role}" in text and "CA:FALSE" in text
        assert ("TLS Web Server Authentication" in text) == (role == "router")
        subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / f"{role}.pem")],
                       check=True, capture_output=True)
    router = subprocess.run(["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-ext", "subjectAltName"],
                            capture_output=True, text=True, check=True).stdout
    assert "IP Address:10.213.9.1" in router and "DNS:router.lab.example" in router and "IP Address:127.0.0.1" in router
    again = subprocess.run(["bash", str(SECURE / "make-certs.sh"), str(out)], capture_output=True, text=True,
                           check=False)
    assert again.returncode == 2 and "--force" in again.stderr


# -- the lab profile ---------------------------------------------------------------------


def test_lab_router_and_client_configs_start_and_carry_a_bench(procs: Processes, workdir: Path,
                                                               router_kind: str) -> None:
    endpoint = _router(procs, DEPLOY / "lab" / "router.json5", "tcp", router_kind)
    with _client(DEPLOY / "lab" / "client.json5", endpoint) as a, _client(DEPLOY / "lab" / "client.json5", endpoint) as b:
        got: list[bytes] = []
        subscriber = b.declare_subscriber(key_expr("lab", Key.FRICTION), lambda s: got.append(s.payload.to_bytes()))
        token = declare_alive(a, "lab", "dashboard")
        time.sleep(0.3)
        a.put(key_expr("lab", Key.FRICTION), b'{"friction_level": 1.5}')
        wait_until(lambda: bool(got), timeout=5, what="the put")
        assert list_alive(b, "lab") == {"lab": {"dashboard"}}
        status = procs.start("status", "status", "--zenoh-config", str(DEPLOY / "lab" / "client.json5"),
                             "--connect", endpoint)
        assert status.wait(60) == 0, status.output()
        assert re.search(r"^\s+lab\s+dashboard\b", status.output(), re.MULTILINE), status.output()
        token.undeclare()
        subscriber.undeclare()


# -- the security profiles ---------------------------------------------------------------


def _check_access_control(configs: Path, endpoint: str, *, bench: str) -> None:
    """A session per role (``configs/<role>.json5``) subscribes to the bench and puts every
    key once; each receives exactly the puts of the roles allowed to make them (its own
    arrive locally, without the router); and each may declare its own alive token only."""
    sessions = {role: _client(configs / f"{role}.json5", endpoint) for role in ROLES}
    try:
        _check_puts(sessions, bench=bench)
        _check_tokens(sessions, bench=bench)
    finally:
        for session in sessions.values():
            session.close()


def _check_puts(sessions: dict[str, zenoh.Session], *, bench: str) -> None:
    received: dict[str, set[tuple[str, str]]] = {role: set() for role in sessions}
    subscribers = []
    for role, session in sessions.items():
        def on_sample(sample: zenoh.Sample, role: str = role) -> None:
            key = str(sample.key_expr).split("/", 2)[2]
            received[role].add((key, sample.payload.to_bytes().decode()))

        subscribers.append(session.declare_subscriber(f"afc/{bench}/**", on_sample))
    time.sleep(0.5)
    for role, session in sessions.items():
        for key in Key:
            session.put(key_expr(bench, key), role.encode())
    expected = {(key.value, role) for role in sessions for key in ALLOWED_PUTS[role]}

    def others(items: set[tuple[str, str]], role: str) -> set[tuple[str, str]]:
        return {item for item in items if item[1] != role}

    wait_until(lambda: all(others(received[r], r) >= others(expected, r) for r in sessions), timeout=5,
               what="every allowed put")
    time.sleep(0.3)  # and nothing else comes late
    for role in sessions:
        assert others(received[role], role) == others(expected, role), role
    for subscriber in subscribers:
        subscriber.undeclare()


def _check_tokens(sessions: dict[str, zenoh.Session], *, bench: str) -> None:
    tokens = [declare_alive(session, bench, role) for role, session in sessions.items()]
    tokens.append(declare_alive(sessions["dashboard"], f"{bench}-x", "emulator"))  # an impostor
    try:
        wait_until(lambda: list_alive(sessions["recorder"], bench).get(bench) == set(ROLES) - {"observer"},
                   timeout=5, what="the tokens of the roles")
        assert list_alive(sessions["recorder"], f"{bench}-x") == {}
    finally:
        for token in tokens:
            token.undeclare()


def _refused(config: Path, endpoint: str) -> str:
    with pytest.raises(TransportError) as refused:
        _client(config, endpoint).close()
    return str(refused.value)


def test_mtls_profile_admits_only_the_lab_certificates_and_enforces_the_roles(
    procs: Processes, workdir: Path, router_kind: str
) -> None:
    _make_certs(workdir / "certs")
    endpoint = _router(procs, SECURE / "mtls" / "router.json5", "tls", router_kind)
    _check_access_control(SECURE / "mtls", endpoint, bench="mtls")
    # No certificate (a TLS client that only checks the router), or one from another CA.
    assert "cannot connect" in _refused(SECURE / "usrpwd" / "observer.json5", endpoint)
    _make_certs(workdir / "rogue" / "certs")
    (workdir / "rogue" / "certs" / "ca.pem").write_bytes((workdir / "certs" / "ca.pem").read_bytes())
    os.chdir(workdir / "rogue")
    assert "cannot connect" in _refused(SECURE / "mtls" / "observer.json5", endpoint)
    os.chdir(workdir)
    if router_kind != "afcbench":
        return
    # No plain TCP at all: the router refuses to listen on it (the clients to connect with it).
    bad = procs.start("router-tcp", "router", "--zenoh-config", str(SECURE / "mtls" / "router.json5"),
                      "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert bad.wait(30) == 1 and "Unsupported protocol: tcp" in bad.output()


def test_usrpwd_profile_admits_only_the_dictionary_users_and_enforces_the_roles(
    procs: Processes, workdir: Path, router_kind: str
) -> None:
    _make_certs(workdir / "certs")
    subprocess.run(["bash", str(SECURE / "make-users.sh"), str(workdir)], check=True, capture_output=True)
    assert stat.S_IMODE((workdir / "users.txt").stat().st_mode) == 0o600
    endpoint = _router(procs, SECURE / "usrpwd" / "router.json5", "tls", router_kind)
    _check_access_control(workdir / "usrpwd", endpoint, bench="usrpwd")
    # The shipped template (its placeholder password), or a user the dictionary does not know.
    assert "cannot connect" in _refused(SECURE / "usrpwd" / "dashboard.json5", endpoint)
    (workdir / "nobody.json5").write_text(
        (workdir / "usrpwd" / "observer.json5").read_text().replace('user: "observer"', 'user: "nobody"'))
    assert "cannot connect" in _refused(workdir / "nobody.json5", endpoint)


# -- lab files ---------------------------------------------------------------------------


@pytest.mark.parametrize("lab", ["lab/bench.toml", "secure/bench.toml"])
def test_shipped_lab_files_plan_every_host(lab: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    parsed = load_lab(DEPLOY / lab)
    planned = {host: plan_host(parsed, host) for host in parsed.hosts}
    roles = {child.name for children in planned.values() for child in children}
    assert {"router", "emulator", "controller"} <= roles
    for children in planned.values():
        for child in children:
            words = child.argv[3:]
            if child.name != "router":
                assert words[words.index("--bench") + 1] == parsed.bench
            config = Path(words[words.index("--zenoh-config") + 1])
            assert config.is_file(), config


@pytest.mark.parametrize(("text", "message"), [
    ('bench = "b"\n[[process]]\nrole = "emulator"\nhost = "a"\nspeed = 2\n', "unknown key 'speed'"),
    ('bench = "b"\n[[process]]\nrole = "plant"\nhost = "a"\n', "role 'plant'"),
    ('bench = "b"\n[[process]]\nrole = "emulator"\nhost = "a"\nlisten = ["tcp/127.0.0.1:1"]\n', "only a router listens"),
    ('bench = "b"\n[[process]]\nrole = "recorder"\nhost = "a"\n', "needs out"),
    ('bench = "b"\n[[process]]\nrole = "controller"\nhost = "a"\nconnect = ["tcp/127.0.0.1"]\n', "host:port"),
    ('bench = "b c"\n[[process]]\nrole = "controller"\nhost = "a"\n', "bench id"),
    ('bench = "b"\nhosts = 1\n', "unknown key 'hosts'"),
    ('bench = "b"\n', "no [[process]]"),
])
def test_bad_lab_files_fail_at_load_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bench.toml"
    path.write_text(text)
    with pytest.raises(LabError, match=re.escape(message)):
        load_lab(path)


def test_a_host_with_nothing_to_run_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    with pytest.raises(LabError, match=r"no process runs on host 'elsewhere' \(hosts: hub, rig, rtbox\)"):
        plan_host(load_lab(DEPLOY / "lab" / "bench.toml"), "elsewhere")
    assert [p.role for p in load_lab(DEPLOY / "lab" / "bench.toml").on_host("hub")] == [
        Role.ROUTER, Role.RECORDER, Role.DASHBOARD]


# -- systemd units -----------------------------------------------------------------------

_UNITS = DEPLOY / "systemd"
_SHIPPED_BINARY = "/opt/afcbench/venv/bin/afcbench"


def _stop(process: subprocess.Popen[bytes]) -> int:
    if process.poll() is None:
        process.terminate()
        try:
            return process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
    return process.wait()


def _environment_file(path: Path) -> dict[str, str]:
    values = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, _, value = line.partition("=")
            values[name.strip()] = value.strip()
    return values


def _exec_start(unit: Path, *, instance: str, env: dict[str, str], replace: dict[str, str]) -> list[str]:
    """The unit's ExecStart as systemd would run it: %i, %%, $$, ${VAR} and whole-word $VAR."""
    line = next(line for line in unit.read_text().splitlines() if line.startswith("ExecStart="))
    text = line.removeprefix("ExecStart=")
    for old, new in replace.items():
        text = text.replace(old, new)
    text = text.replace("%%", "\0percent").replace("%i", instance).replace("\0percent", "%")
    words: list[str] = []
    for word in shlex.split(text):
        whole = re.fullmatch(r"\$([A-Za-z_][A-Za-z0-9_]*)", word)
        if whole:
            words += env.get(whole.group(1), "").split()
            continue
        word = re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}", lambda m: env.get(m.group(1), ""), word)
        words.append(word.replace("$$", "$"))
    return words


def test_systemd_units_verify_and_run_a_bench(procs: Processes, workdir: Path) -> None:
    units = sorted(_UNITS.glob("afcbench-*@.service"))
    assert [u.name for u in units] == [f"afcbench-{r}@.service" for r in
                                       ("controller", "dashboard", "emulator", "recorder", "router")]
    # verify checks that the command exists: the installed console script (or, where the
    # package is not installed, the interpreter stands in for it).
    afcbench = shutil.which("afcbench") or sys.executable
    checked = workdir / "units"
    checked.mkdir()
    for unit in units:
        text = unit.read_text()
        assert re.search(r"^Restart=(always|on-failure)$", text, re.MULTILINE) and "RestartSec=" in text, unit
        (checked / unit.name.replace("@", "@t")).write_text(text.replace(_SHIPPED_BINARY, afcbench))
    if shutil.which("systemd-analyze"):
        verify = subprocess.run(["systemd-analyze", "verify", *sorted(map(str, checked.iterdir()))],
                                capture_output=True, text=True, check=False)
        assert verify.returncode == 0 and not verify.stderr.strip(), verify.stderr

    # The units' command lines, with the example settings, start a secure bench.
    _make_certs(workdir / "certs")
    port = free_port()
    state = workdir / "state"
    state.mkdir()
    env = _environment_file(_UNITS / "bench.env.example") | _environment_file(_UNITS / "router.env.example")
    env = {k: v.replace("/opt/afcbench/src/deploy", str(DEPLOY)) for k, v in env.items()}
    env |= {"AFCBENCH_ROUTER_ARGS": f"--listen tls/127.0.0.1:{port}", "AFCBENCH_CONNECT": f"--connect tls/127.0.0.1:{port}"}
    replace = {_SHIPPED_BINARY: f"{sys.executable} -m afcbench.cli", "/var/lib/afcbench": str(state)}
    process_env = dict(os.environ, PYTHONPATH=str(ROOT), **env)
    started: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for role in ("router", "controller", "emulator", "recorder"):
            argv = _exec_start(_UNITS / f"afcbench-{role}@.service", instance="unit1", env=env, replace=replace)
            log = (workdir / "logs" / f"unit-{role}.log").open("wb")
            started[role] = subprocess.Popen(argv, env=process_env, stdout=log, stderr=subprocess.STDOUT)
            log.close()
            if role == "router":
                wait_for_port(port)
        everyone = {"router", "emulator", "controller", "recorder"}
        with _client(SECURE / "mtls" / "observer.json5", f"tls/127.0.0.1:{port}") as observer:
            wait_until(lambda: list_alive(observer, "unit1").get("unit1") == everyone, timeout=30,
                       what="every unit's liveliness token")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["status", "--json", "--zenoh-config", str(SECURE / "mtls" / "observer.json5"),
                         "--connect", f"tls/127.0.0.1:{port}"]) == 0
        assert json.loads(out.getvalue())["benches"] == {"unit1": ["router", "emulator", "controller", "recorder"]}
    finally:
        codes = {role: _stop(process) for role, process in reversed(started.items())}
    assert codes == {"emulator": 0, "controller": 0, "recorder": 0, "router": 0}, (workdir / "logs")
    recordings = list(state.glob("unit1-*.mcap"))
    assert len(recordings) == 1 and recordings[0].stat().st_size > 0
