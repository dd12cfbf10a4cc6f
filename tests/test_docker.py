"""Static checks of docker/docker-compose.yml and docker/*.Dockerfile against the real binaries.

No Docker engine is needed (nor used): the compose file and the Dockerfiles are parsed, and
every program, subcommand, flag, flag value, environment variable and port they use is checked
against the `--help` of the real programs (target/release/rewire-learner, rewire-proxy, rewire,
and `python -m rewire_envserver` of this interpreter). The attack config the proxy mounts is
loaded by the real rewire-proxy with a toy checkpoint in place of the clean learner's.
tests/test_compose.py runs the same files on a real Docker engine (make compose-test).

Run:  .venv/bin/python -m pytest -q tests/test_docker.py   (after `make build`)
"""

from __future__ import annotations

import fnmatch
import functools
import json
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

REPO = Path(__file__).resolve().parent.parent
COMPOSE = REPO / "docker" / "docker-compose.yml"
RELEASE = REPO / "target" / "release"
# The programs a service may run, and how to run them here for their --help.
RUST_BINS = ("rewire-learner", "rewire-proxy", "rewire")
ENVSERVER = "python -m rewire_envserver"
# Flags whose value is an address a program listens on, and the ones it connects to.
LISTEN_FLAGS = ("--listen", "--control-listen", "--port")
CONTROL_FLAGS = ("--control-listen",)
ENDPOINT_FLAGS = ("--endpoint", "--upstream")
# Flags whose value is a path the program writes (outputs) or reads (inputs).
OUTPUT_FLAGS = ("--out", "--audit-dir")
INPUT_FLAGS = ("--checkpoint",)
ALLOWED_CONDITIONS = {"service_healthy", "service_completed_successfully"}
# Runtime bases known to ship bash (for the /dev/tcp health check).
BASH_BASES = ("debian:", "python:")
SHELL_WORDS = {"for", "do", "done", "if", "then", "else", "fi", "while", "in", "exec"}


# ---------------------------------------------------------------------------------------------
# The real programs' help


def _argv(program: str) -> list[str]:
    if program == ENVSERVER:
        return [sys.executable, "-m", "rewire_envserver"]
    path = RELEASE / program
    if not path.is_file():
        pytest.fail(f"{path} is missing: run `make build` (cargo build --release --workspace --bins)")
    return [str(path)]


@functools.lru_cache(maxsize=None)
def help_text(program: str, *subcommands: str) -> str:
    cmd = _argv(program) + list(subcommands) + ["--help"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=30, cwd=REPO)
    if run.returncode != 0:
        pytest.fail(f"`{' '.join(cmd)}` failed ({run.returncode}): {run.stderr.strip()}")
    return run.stdout


@dataclass
class Option:
    takes_value: bool
    description: str = ""


@dataclass
class Help:
    text: str
    options: dict[str, Option]
    commands: set[str]
    required: set[str]
    positional: bool

    def default(self, flag: str) -> str | None:
        option = self.options.get(flag)
        m = option and re.search(r"[\[(]default: ([^\])]+)[\])]", option.description)
        return m.group(1).strip() if m else None

    def possible_values(self, flag: str) -> list[str] | None:
        option = self.options.get(flag)
        m = option and re.search(r"\[possible values: ([^\]]+)\]", option.description)
        return [v.strip() for v in m.group(1).split(",")] if m else None


@functools.lru_cache(maxsize=None)
def parse_help(program: str, *subcommands: str) -> Help:
    """Options (clap `--flag <V>` or argparse `--flag V`), subcommands, required flags."""
    text = help_text(program, *subcommands)
    options: dict[str, Option] = {}
    current: Option | None = None
    commands: set[str] = set()
    section = ""
    for line in text.splitlines():
        if re.match(r"^\S.*:$", line) or re.match(r"^(usage|Usage):", line):
            section = line.split(":")[0].lower()
            current = None
            continue
        m = re.match(r"^\s+(?:-\w(?: [A-Z_]+)?, )?(--[a-z0-9][a-z0-9-]*)(?:[ =](<[^>]+>|[A-Z][A-Z0-9_]*))?(.*)$", line)
        if m:
            current = options[m.group(1)] = Option(bool(m.group(2)), m.group(3))
            continue
        if section == "commands":
            m = re.match(r"^\s+([a-z][a-z0-9-]*)\s", line + " ")
            if m:
                commands.add(m.group(1))
            continue
        if current is not None:
            current.description += " " + line.strip()
    usage = next((p for p in text.split("\n\n") if p.lower().startswith("usage:")), "")
    assert usage, f"`{program} {' '.join(subcommands)} --help` has no usage paragraph"
    usage = usage.split(":", 1)[1]
    bare = re.sub(r"\[[^\[\]]*\]", "", re.sub(r"\[[^\[\]]*\]", "", usage))
    required = set(re.findall(r"(--[a-z0-9-]+)", bare))
    without_flags = re.sub(r"--[a-z0-9-]+ <[^>]+>", "", bare)
    positional = bool(re.search(r"<[A-Z_]+>|\b[A-Z_]{2,}\b", without_flags.replace(program, "")))
    return Help(text, options, commands, required, positional)


# ---------------------------------------------------------------------------------------------
# Invocations: a program with its subcommands and flags


@dataclass
class Invocation:
    program: str
    subcommands: tuple[str, ...]
    flags: dict[str, str | None] = field(default_factory=dict)
    positional: list[str] = field(default_factory=list)
    where: str = ""

    def help(self) -> Help:
        return parse_help(self.program, *self.subcommands)

    def value(self, flag: str) -> str | None:
        """The flag's value as given, else its default from --help."""
        if flag in self.flags:
            return self.flags[flag]
        return self.help().default(flag) if flag in self.help().options else None


def program_of(argv: list[str]) -> tuple[str, list[str]] | None:
    if not argv:
        return None
    name = Path(argv[0]).name
    if name in RUST_BINS:
        return name, argv[1:]
    if re.fullmatch(r"python3?(\.\d+)?", name) and argv[1:3] == ["-m", "rewire_envserver"]:
        return ENVSERVER, argv[3:]
    return None


def parse_invocation(argv: list[str], where: str) -> Invocation:
    """Walks argv like clap/argparse would: subcommands, flags (with or without values)."""
    found = program_of(argv)
    assert found, f"{where}: unknown program {argv[:3]} (expected one of {RUST_BINS} or {ENVSERVER})"
    program, args = found
    inv = Invocation(program, (), where=where)
    i = 0
    while i < len(args):
        arg = args[i]
        help_ = inv.help()
        if arg.startswith("--"):
            flag, eq, inline = arg.partition("=")
            assert flag in help_.options, (
                f"{where}: `{' '.join((program,) + inv.subcommands)}` has no flag {flag} "
                f"(see its --help)"
            )
            option = help_.options[flag]
            if option.takes_value:
                if eq:
                    value = inline
                else:
                    assert i + 1 < len(args), f"{where}: {flag} needs a value"
                    i += 1
                    value = args[i]
                allowed = help_.possible_values(flag)
                assert allowed is None or value in allowed, (
                    f"{where}: {flag} {value!r} is not one of {allowed}"
                )
                inv.flags[flag] = value
            else:
                assert not eq, f"{where}: {flag} takes no value"
                inv.flags[flag] = None
        elif arg.startswith("-") and len(arg) > 1:
            pytest.fail(f"{where}: short flag {arg}: use the long form, it is what --help lists")
        elif help_.commands and not inv.positional:
            assert arg in help_.commands, (
                f"{where}: `{' '.join((program,) + inv.subcommands)}` has no subcommand {arg!r} "
                f"(it has {sorted(help_.commands)})"
            )
            inv.subcommands += (arg,)
        else:
            assert help_.positional, f"{where}: unexpected argument {arg!r} for {program}"
            inv.positional.append(arg)
        i += 1
    help_ = inv.help()
    assert not help_.commands or inv.subcommands and not parse_help(program, *inv.subcommands).commands, (
        f"{where}: {program} needs a subcommand"
    )
    missing = help_.required - set(inv.flags)
    assert not missing, f"{where}: `{program} {' '.join(inv.subcommands)}` requires {sorted(missing)}"
    return inv


def shell_commands(script: str) -> tuple[list[tuple[list[str], list[str]]], dict[str, list[str]]]:
    """Simple commands of a shell script as (argv, redirection targets), and the values of each
    `for NAME in VALUES` loop variable. Compose's `$$` is the shell's `$`."""
    script = script.replace("$$", "$")
    out, loop_vars = [], {}
    for line in script.splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        tokens = list(lexer)
        segment: list[str] = []
        for token in tokens + [";"]:
            if token in (";", "&&", "||", "|", "&"):
                argv, redirects = [], []
                it = iter(segment)
                for t in it:
                    if t in (">", ">>", "<", "<>"):
                        redirects.append(next(it, ""))
                    elif not argv and t in SHELL_WORDS:
                        if t == "for":
                            rest = list(it)
                            assert len(rest) >= 2 and rest[1] == "in", f"cannot read the loop {line!r}"
                            loop_vars[rest[0]] = rest[2:]
                            break
                    else:
                        argv.append(t)
                if argv:
                    out.append((argv, redirects))
                segment = []
            else:
                segment.append(token)
    return out, loop_vars


# ---------------------------------------------------------------------------------------------
# Dockerfiles


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[tuple[str, str]] = field(default_factory=list)

    def all(self, keyword: str) -> list[str]:
        return [args for kw, args in self.instructions if kw == keyword]

    def last(self, keyword: str) -> str | None:
        found = self.all(keyword)
        return found[-1] if found else None


def parse_dockerfile(path: Path, build_args: dict[str, str] | None = None) -> list[Stage]:
    """The stages, with `${ARG}` in FROM resolved from the global ARGs' defaults (or
    `build_args`). A stage built FROM an earlier stage takes that stage's base and inherits its
    instructions, so that the runtime stage's ENV, COPY and USER include what it builds on."""
    lines, joined = [], ""
    for raw in path.read_text().splitlines():
        if raw.strip().startswith("#"):
            continue  # comments, also inside continued instructions (Docker drops them too)
        if raw.rstrip().endswith("\\"):
            joined += raw.rstrip()[:-1] + " "
            continue
        joined += raw
        if joined.strip():
            lines.append(joined.strip())
        joined = ""
    assert not joined.strip(), f"{path}: dangling line continuation"
    stages: list[Stage] = []
    global_args: dict[str, str] = {}
    for line in lines:
        keyword, _, args = line.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            m = re.fullmatch(r"(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?", args.strip(), re.I)
            assert m, f"{path}: cannot parse FROM {args}"
            values = {**global_args, **(build_args or {})}

            def arg(match: re.Match) -> str:
                assert match.group(1) in values, f"{path}: FROM uses ${{{match.group(1)}}}, no global ARG"
                return values[match.group(1)]

            base = re.sub(r"\$\{?(\w+)\}?", arg, m.group(1))
            parent = next((s for s in stages if s.name == base), None)
            stage = Stage(parent.base if parent else base, m.group(2))
            if parent:
                stage.instructions = list(parent.instructions)
            stages.append(stage)
        elif not stages and keyword == "ARG":
            name, _, default = args.strip().partition("=")
            global_args[name] = default
        else:
            assert stages, f"{path}: {keyword} before FROM"
            stages[-1].instructions.append((keyword, args.strip()))
    assert stages, f"{path}: no FROM"
    return stages


def exec_form(args: str, where: str) -> list[str]:
    assert args.startswith("["), f"{where}: use the exec (JSON) form, got {args!r}"
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), where
    return value


def copy_args(args: str) -> tuple[dict[str, str], list[str], str]:
    words = shlex.split(args)
    opts = dict(w[2:].split("=", 1) for w in words if w.startswith("--") and "=" in w)
    rest = [w for w in words if not w.startswith("--")]
    return opts, rest[:-1], rest[-1]


# ---------------------------------------------------------------------------------------------
# The compose file, resolved per service


@dataclass
class Service:
    name: str
    spec: dict
    dockerfile: Path
    context: Path
    stages: list[Stage]
    argv: list[str]
    invocations: list[Invocation]
    redirects: list[str]
    loop_vars: dict[str, list[str]]
    health_argv: list[str] | None
    env: dict[str, str]

    @property
    def runtime(self) -> Stage:
        return self.stages[-1]

    def listen_ports(self) -> dict[str, int]:
        ports = {}
        for inv in self.invocations:
            for flag in LISTEN_FLAGS:
                value = inv.value(flag)
                if value:
                    ports[flag] = int(value.rsplit(":", 1)[-1])
        return ports

    def mounts(self) -> list[tuple[str, str, bool]]:
        """(source, target, is_bind) of every volume entry."""
        out = []
        for entry in self.spec.get("volumes") or []:
            assert isinstance(entry, str), f"{self.name}: use the short volume syntax SRC:DST[:MODE]"
            source, target = entry.split(":")[:2]
            out.append((source, target, source.startswith((".", "/"))))
        return out

    def named_mount(self, path: str) -> str | None:
        for source, target, bind in self.mounts():
            if not bind and (path == target or path.startswith(target.rstrip("/") + "/")):
                return source
        return None


def command_list(value, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return shlex.split(value)
    assert isinstance(value, list), f"{where}: command must be a string or a list"
    return [str(v) for v in value]


def resolve_invocations(argv: list[str], where: str) -> tuple[list[Invocation], list[str], dict]:
    """The invocations of a command (one, or those of an `sh -c` script), the script's
    redirection targets and its loop variables."""
    if argv and Path(argv[0]).name in ("sh", "bash") and len(argv) >= 3 and re.fullmatch(r"-\w*c\w*", argv[1]):
        invocations, redirects = [], []
        commands, loop_vars = shell_commands(argv[2])
        for sub, targets in commands:
            redirects += targets
            if program_of(sub):
                invocations.append(parse_invocation(sub, f"{where} (script: {' '.join(sub[:2])})"))
        assert invocations, f"{where}: the script runs none of {RUST_BINS} / {ENVSERVER}"
        return invocations, redirects, loop_vars
    return [parse_invocation(argv, where)], [], {}


@functools.lru_cache(maxsize=1)
def compose() -> dict:
    assert COMPOSE.is_file(), f"{COMPOSE} is missing"
    doc = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), "no services in the compose file"
    return doc


@functools.lru_cache(maxsize=1)
def services() -> dict[str, Service]:
    out = {}
    for name, spec in compose()["services"].items():
        where = f"service {name}"
        build = spec.get("build")
        assert isinstance(build, dict), f"{where}: needs build: {{context, dockerfile}}"
        context = (COMPOSE.parent / build.get("context", ".")).resolve()
        dockerfile = context / build["dockerfile"]
        assert dockerfile.is_file(), f"{where}: {dockerfile} does not exist"
        stages = parse_dockerfile(dockerfile)
        runtime = stages[-1]
        image_entry = exec_form(runtime.last("ENTRYPOINT") or "[]", f"{dockerfile} ENTRYPOINT")
        image_cmd = exec_form(runtime.last("CMD") or "[]", f"{dockerfile} CMD")
        if "entrypoint" in spec:
            entry = command_list(spec["entrypoint"], where)
            cmd = command_list(spec.get("command"), where)
        else:
            entry = image_entry
            cmd = command_list(spec["command"], where) if "command" in spec else image_cmd
        argv = entry + cmd
        invocations, redirects, loop_vars = resolve_invocations(argv, where)
        health = spec.get("healthcheck")
        if health is not None:
            test = health["test"]
            if isinstance(test, str):
                health_argv = ["sh", "-c", test]
            elif test[0] == "CMD-SHELL":
                health_argv = ["sh", "-c", test[1]]
            else:
                assert test[0] == "CMD", f"{where}: healthcheck test must start with CMD or CMD-SHELL"
                health_argv = test[1:]
        elif runtime.last("HEALTHCHECK"):
            hc = runtime.last("HEALTHCHECK")
            health_argv = exec_form(hc[hc.index("CMD") + 3 :].strip(), f"{dockerfile} HEALTHCHECK")
        else:
            health_argv = None
        env: dict[str, str] = {}
        for args in runtime.all("ENV"):
            for word in shlex.split(args):
                key, _, value = word.partition("=")
                env[key] = value
        environment = spec.get("environment") or {}
        if isinstance(environment, list):
            environment = dict(e.partition("=")[::2] for e in environment)
        env.update({k: str(v) for k, v in environment.items()})
        out[name] = Service(
            name, spec, dockerfile, context, stages, argv, invocations, redirects, loop_vars, health_argv, env
        )
    return out


def health_port(service: Service) -> int:
    """The port the health check probes; asserts it is a probe this repo can run."""
    argv, where = service.health_argv, f"service {service.name} healthcheck"
    assert argv, f"{where}: missing"
    if Path(argv[0]).name.startswith("python") and argv[1].endswith("grpc_health_check.py"):
        copied = {
            copy_args(args)[2]: copy_args(args)[1]
            for args in service.runtime.all("COPY")
        }
        assert argv[1] in copied, f"{where}: {argv[1]} is not COPYed into the image"
        source = service.context / copied[argv[1]][0]
        assert source.is_file(), f"{where}: {source} does not exist"
        host, port = argv[2].rsplit(":", 1)
        assert host in ("127.0.0.1", "localhost"), f"{where}: probe loopback, not {host}"
        if len(argv) > 3:
            package, _, svc = argv[3].rpartition(".")
            proto = "\n".join(p.read_text() for p in (REPO / "proto").rglob("*.proto"))
            assert f"package {package};" in proto and re.search(rf"service {svc}\b", proto), (
                f"{where}: no service {argv[3]} in proto/"
            )
        return int(port)
    if Path(argv[0]).name == "rewire" and argv[1:2] == ["health"]:
        inv = parse_invocation(argv, where)
        m = re.fullmatch(r"http://(127\.0\.0\.1|localhost):(\d+)", inv.flags.get("--endpoint") or "")
        assert m, f"{where}: probe loopback with --endpoint http://127.0.0.1:PORT"
        copies = [copy_args(a) for a in service.runtime.all("COPY")]
        assert any("from" in o and Path(src[0]).name == "rewire" for o, src, _ in copies), (
            f"{where}: the image does not ship the rewire binary"
        )
        if inv.flags.get("--service"):
            package, _, svc = inv.flags["--service"].rpartition(".")
            proto = "\n".join(p.read_text() for p in (REPO / "proto").rglob("*.proto"))
            assert f"package {package};" in proto and re.search(rf"service {svc}\b", proto), (
                f"{where}: no service {inv.flags['--service']} in proto/"
            )
        return int(m.group(2))
    if Path(argv[0]).name == "bash" and argv[1] == "-c":
        m = re.fullmatch(r"(?:exec )?\d*<?>?\s*/dev/tcp/(127\.0\.0\.1|localhost)/(\d+)|:?\s*<\s*/dev/tcp/(127\.0\.0\.1|localhost)/(\d+)", argv[2].strip())
        assert m, f"{where}: cannot read the /dev/tcp probe {argv[2]!r}"
        assert service.runtime.base.startswith(BASH_BASES), f"{where}: {service.runtime.base} may lack bash"
        return int(m.group(2) or m.group(4))
    pytest.fail(f"{where}: unknown probe {argv}")


# ---------------------------------------------------------------------------------------------
# The tests


def test_every_command_and_flag_exists_in_the_binaries():
    for service in services().values():
        assert service.invocations, f"service {service.name}: runs no known program"
        # The image's own default command must be valid too (docker run IMAGE).
        runtime = service.runtime
        entry = exec_form(runtime.last("ENTRYPOINT") or "[]", f"{service.dockerfile} ENTRYPOINT")
        cmd = exec_form(runtime.last("CMD") or "[]", f"{service.dockerfile} CMD")
        if cmd != ["--help"]:
            parse_invocation(entry + cmd, f"{service.dockerfile.name} ENTRYPOINT+CMD")
        else:
            assert program_of(entry), f"{service.dockerfile.name}: ENTRYPOINT {entry} is no known program"


def test_environment_variables_exist():
    for service in services().values():
        helps = " ".join(inv.help().text for inv in service.invocations)
        for name in service.env:
            if not name.startswith("REWIRE_"):
                continue
            if re.search(rf"\b{name}\b", helps):
                continue
            # Read by the envserver package itself rather than by its command line.
            sources = " ".join(p.read_text() for p in (REPO / "envserver" / "rewire_envserver").glob("*.py"))
            uses_python = any(inv.program == ENVSERVER for inv in service.invocations)
            assert uses_python and f'"{name}"' in sources, (
                f"service {service.name}: {name} is in no --help of {[i.program for i in service.invocations]}"
            )


def test_ports_expose_healthchecks_and_endpoints():
    all_services = services()
    published = []
    for service in all_services.values():
        where = f"service {service.name}"
        ports = service.listen_ports()
        expose = {int(str(p).split("/")[0]) for p in service.spec.get("expose") or []}
        image_expose = {int(p.split("/")[0]) for args in service.runtime.all("EXPOSE") for p in args.split()}
        for flag, port in ports.items():
            assert port in expose, f"{where}: listens on {port} ({flag}) but does not expose it"
            assert port in image_expose, f"{where}: {service.dockerfile.name} does not EXPOSE {port} ({flag})"
        for inv in service.invocations:
            for flag in LISTEN_FLAGS:
                value = inv.flags.get(flag)
                if flag == "--port" and value is not None:
                    host = inv.value("--host")
                    assert host == "0.0.0.0", f"{where}: --host {host} is unreachable from the network"
                elif value is not None and flag not in CONTROL_FLAGS:
                    assert value.startswith("0.0.0.0:"), f"{where}: {flag} {value} is unreachable from the network"
            control = inv.value("--control-listen") if "--control-listen" in inv.help().options else None
            if control and not control.startswith(("127.", "localhost", "[::1]")):
                assert "--control-token" in inv.flags or "REWIRE_CONTROL_TOKEN" in service.env, (
                    f"{where}: a non-loopback --control-listen needs --control-token / REWIRE_CONTROL_TOKEN"
                )
        if service.health_argv is not None or ports:
            assert health_port(service) in ports.values(), (
                f"{where}: the healthcheck probes {health_port(service)}, it listens on {ports}"
            )
        for inv in service.invocations:
            for flag in ENDPOINT_FLAGS:
                value = inv.flags.get(flag)
                if value is None or value.startswith("toy://"):
                    continue
                m = re.fullmatch(r"http://([a-z0-9-]+):(\d+)", value)
                assert m, f"{where}: {flag} {value} is not http://SERVICE:PORT"
                target, port = m.group(1), int(m.group(2))
                assert target in all_services, f"{where}: {flag} names no service {target}"
                listens = all_services[target].listen_ports()
                assert port in listens.values(), f"{where}: {target} does not listen on {port} ({listens})"
                control = {listens[f] for f in CONTROL_FLAGS if f in listens}
                assert port not in control, f"{where}: {flag} points at {target}'s control port"
                dep = (service.spec.get("depends_on") or {}).get(target, {})
                assert dep.get("condition") == "service_healthy", (
                    f"{where}: connects to {target} but does not depend on it being service_healthy"
                )
        for mapping in service.spec.get("ports") or []:
            published.append((service, str(mapping)))
    control_ports = {p for s in all_services.values() for f, p in s.listen_ports().items() if f in CONTROL_FLAGS}
    control_ports.add(50053)
    for service, mapping in published:
        numbers = {int(n) for n in re.findall(r"\d+", mapping.split("/")[0].rsplit(":", 2)[-1])}
        numbers |= {int(n) for n in re.findall(r"(\d+)(?:/\w+)?$", mapping)}
        assert not numbers & control_ports, f"service {service.name}: publishes the control port ({mapping})"


def test_depends_on_and_network():
    all_services = services()
    networks = compose().get("networks", {})
    assert networks, "no networks: the services must share a private network"
    for name, net in networks.items():
        assert (net or {}).get("internal") is True, f"network {name} must be internal: true"
    for service in all_services.values():
        where = f"service {service.name}"
        nets = service.spec.get("networks")
        assert nets and set(nets) <= set(networks), f"{where}: must be on the compose networks {list(networks)}"
        depends = service.spec.get("depends_on") or {}
        assert isinstance(depends, dict), f"{where}: depends_on must use the long form with condition"
        for target, spec in depends.items():
            assert target in all_services, f"{where}: depends_on an unknown service {target}"
            condition = (spec or {}).get("condition")
            assert condition in ALLOWED_CONDITIONS, f"{where}: depends_on {target} with condition {condition}"
            other = all_services[target]
            if condition == "service_healthy":
                assert other.health_argv, f"{where}: waits for {target} to be healthy, it has no healthcheck"
                assert other.listen_ports(), f"{where}: {target} is a one-shot job, not a server"
            else:
                assert not other.listen_ports(), f"{where}: {target} is a server; it never completes"
                assert other.spec.get("restart", "no") == "no", f"{where}: {target} must not restart"


def produced_by(path: str) -> list[str]:
    """The services whose output directory (--out, --audit-dir) holds `path`."""
    return [
        s.name
        for s in services().values()
        for inv in s.invocations
        for flag in OUTPUT_FLAGS
        if inv.flags.get(flag) and (path + "/").startswith(inv.flags[flag].rstrip("/") + "/")
    ]


def expand(path: str, variables: dict[str, list[str]], where: str) -> list[str]:
    """`path` with each shell variable replaced by each value of its `for` loop."""
    m = re.search(r"\$\{?(\w+)\}?", path)
    if not m:
        return [path]
    assert m.group(1) in variables, f"{where}: {path} uses ${m.group(1)}, set by no `for` loop"
    return [
        p
        for value in variables[m.group(1)]
        for p in expand(path[: m.start()] + value + path[m.end() :], variables, where)
    ]


def waits_for_completion(service: Service, producer: str) -> bool:
    """True if, through depends_on, `service` starts only after `producer` completed."""
    seen, todo = set(), [service.name]
    while todo:
        current = todo.pop()
        for target, spec in (services()[current].spec.get("depends_on") or {}).items():
            if target == producer and spec.get("condition") == "service_completed_successfully":
                return True
            if target not in seen:
                seen.add(target)
                todo.append(target)
    return False


def attack_config(service: Service) -> tuple[Path, dict] | None:
    for inv in service.invocations:
        path = inv.flags.get("--attack-config")
        if path is None:
            continue
        for source, target, bind in service.mounts():
            if bind and target == path:
                local = (COMPOSE.parent / source).resolve()
                assert local.is_file(), f"service {service.name}: mounts {local}, which does not exist"
                return local, tomllib.loads(local.read_text())
        pytest.fail(f"service {service.name}: --attack-config {path} is not bind-mounted from a file")
    return None


def test_volumes_and_paths():
    volumes = compose().get("volumes", {})
    assert "results" in volumes, "the named volume `results` is missing"
    for service in services().values():
        where = f"service {service.name}"
        for source, target, bind in service.mounts():
            if bind:
                assert (COMPOSE.parent / source).exists(), f"{where}: bind source {source} does not exist"
            else:
                assert source in volumes, f"{where}: volume {source} is not declared"
        writes = [inv.flags[f] for inv in service.invocations for f in OUTPUT_FLAGS if inv.flags.get(f)]
        for path in [p for w in writes + service.redirects for p in expand(w, service.loop_vars, where)]:
            assert service.named_mount(path), f"{where}: writes {path} outside a named volume"
        reads = [inv.flags[f] for inv in service.invocations for f in INPUT_FLAGS if inv.flags.get(f)]
        config = attack_config(service)
        if config:
            policy = config[1].get("target", {}).get("policy")
            assert policy, f"{config[0]}: no target.policy"
            reads.append(policy)
        for path in [p for r in reads for p in expand(r, service.loop_vars, where)]:
            assert service.named_mount(path), f"{where}: reads {path} outside a named volume"
            producers = produced_by(path)
            assert producers, f"{where}: no service writes {path}"
            assert any(waits_for_completion(service, p) for p in producers), (
                f"{where}: reads {path} but does not wait for {producers} to complete"
            )


def dockerignored(path: str) -> bool:
    """Whether .dockerignore leaves `path` out of the build context: the last pattern that
    matches it or one of its parent directories decides (`!` lets it back in)."""
    parts = path.strip("/").split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    result = False
    for line in (REPO / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        keep = line.startswith("!")
        pattern = line.lstrip("!").strip("/").replace("**/", "*")
        if any(fnmatch.fnmatch(prefix, pattern) for prefix in prefixes):
            result = not keep
    return result


def test_dockerfiles():
    seen = set()
    for s in ("target", ".venv", "runs", "target/release/deps"):
        assert dockerignored(s), f".dockerignore must exclude {s}/"
    for service in services().values():
        if service.dockerfile in seen:
            continue
        seen.add(service.dockerfile)
        where = service.dockerfile.name
        names = []
        for stage in service.stages:
            for keyword in ("COPY", "ADD"):
                for args in stage.all(keyword):
                    opts, sources, _ = copy_args(args)
                    if "from" in opts:
                        assert opts["from"] in names, f"{where}: COPY --from={opts['from']} is no earlier stage"
                        continue
                    for source in sources:
                        assert (service.context / source).exists(), f"{where}: COPY source {source} does not exist"
                        assert not dockerignored(source), f"{where}: COPY source {source} is in .dockerignore"
            for args in stage.all("RUN"):
                for mount in re.findall(r"--mount=(\S+)", args):
                    spec = dict(kv.split("=", 1) for kv in mount.split(",") if "=" in kv)
                    if spec.get("type") == "bind" and "from" not in spec:
                        source = spec["source"]
                        assert not dockerignored(source), f"{where}: bind mount {source} is in .dockerignore"
            names.append(stage.name)
        runtime = service.runtime
        user = runtime.last("USER")
        assert user and user.split(":")[0] not in ("root", "0"), f"{where}: the runtime stage needs a non-root USER"
        runs = " ".join(runtime.all("RUN"))
        assert user.isdigit() or re.search(rf"user(add|\s+add)\b[^&]*\b{re.escape(user)}\b", runs), (
            f"{where}: USER {user} is never created in the runtime stage"
        )
        assert re.search(r"(-slim|alpine|distroless)", runtime.base), f"{where}: {runtime.base} is not a small base"
        entry = exec_form(runtime.last("ENTRYPOINT") or "[]", f"{where} ENTRYPOINT")
        found = program_of(entry)
        assert found, f"{where}: ENTRYPOINT {entry} is no known program"
        if found[0] in RUST_BINS:
            assert len(service.stages) >= 2, f"{where}: build the Rust binary in a separate builder stage"
            builder = " ".join(" ".join(s.all("RUN")) for s in service.stages[:-1])
            m = re.search(r"cargo build\b[^&]*--release[^&]*-p\s+(\S+)", builder)
            assert m, f"{where}: no `cargo build --release -p CRATE` in the builder"
            assert (REPO / "crates" / m.group(1) / "Cargo.toml").is_file(), f"{where}: no crate {m.group(1)}"
            copies = [copy_args(a) for a in runtime.all("COPY")]
            assert any("from" in o and Path(src[0]).name == found[0] for o, src, _ in copies), (
                f"{where}: the runtime stage does not copy the {found[0]} binary from the builder"
            )


@pytest.fixture(scope="module")
def toy_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """For every `rewire-learner train --out DIR` of the compose file, a checkpoint of the same
    env and algorithm from the in-process toy env (toy://): same spaces, trained in < 1 s."""
    out = {}
    for service in services().values():
        for inv in service.invocations:
            if inv.subcommands != ("train",):
                continue
            directory = tmp_path_factory.mktemp(service.name)
            run = subprocess.run(
                _argv("rewire-learner") + [
                    "train", "--endpoint", "toy://", "--env", inv.flags["--env"],
                    "--algo", inv.flags["--algo"], "--steps", "300", "--out", str(directory),
                    "--quiet", "--set", "learning_starts=64", "--set", "eval_episodes=1",
                ],
                capture_output=True, text=True, timeout=30,
            )
            assert run.returncode == 0, f"toy training for {service.name}: {run.stderr}"
            out[inv.flags["--out"]] = directory / "checkpoint"
    return out


def test_eval_commands_run_on_a_toy_checkpoint(toy_checkpoints):
    """Each `rewire-learner eval` of the compose file, on the toy env and a toy checkpoint: the
    --trigger JSON (and every other value) must be accepted by the real binary."""
    evals = [(s, i) for s in services().values() for i in s.invocations if i.subcommands == ("eval",)]
    assert evals, "no service runs rewire-learner eval"
    for service, inv in evals:
        checkpoint = next(iter(toy_checkpoints.values()))
        args = ["eval"]
        for flag, value in inv.flags.items():
            value = {"--endpoint": "toy://", "--checkpoint": str(checkpoint), "--episodes": "1"}.get(flag, value)
            args += [flag] + ([value] if value is not None else [])
        run = subprocess.run(_argv("rewire-learner") + args, capture_output=True, text=True, timeout=30)
        assert run.returncode == 0, f"service {service.name}: `rewire-learner {' '.join(args)}`: {run.stderr}"
        json.loads(run.stdout)


def test_attack_config_loads_in_the_real_proxy(tmp_path, toy_checkpoints):
    """The proxy mounts docker/cartpole-attack.toml: the real rewire-proxy must accept it. The
    clean learner's π_n is replaced by a toy checkpoint of the same spaces (CartPole-v1)."""
    proxies = [s for s in services().values() if attack_config(s)]
    assert proxies, "no service runs rewire-proxy with --attack-config"
    for service in proxies:
        path, config = attack_config(service)
        inv = next(i for i in service.invocations if i.program == "rewire-proxy")
        policy = config["target"]["policy"]
        checkpoint = next((c for out, c in toy_checkpoints.items() if policy.startswith(out)), None)
        assert checkpoint, f"{path}: no learner of the compose file writes {policy}"
        text = path.read_text().replace(policy, str(checkpoint))
        assert text != path.read_text()
        local = tmp_path / path.name
        local.write_text(text)
        args = ["--attack-config", str(local), "--listen", "127.0.0.1:0", "--control-listen", "127.0.0.1:0"]
        if "--attack" in inv.flags:
            args += ["--attack", inv.flags["--attack"]]
        proxy = subprocess.Popen(
            _argv("rewire-proxy") + args,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            line = proxy.stdout.readline()
            if not line.startswith("rewire-proxy listening"):
                proxy.wait(timeout=10)
                pytest.fail(f"rewire-proxy refused {path}: {proxy.stderr.read().strip()}")
        finally:
            proxy.terminate()
            proxy.wait(timeout=10)
