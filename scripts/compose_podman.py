#!/usr/bin/env python3
"""Services of a compose file as ``podman run`` arguments, for a host without a compose tool or a bridge network.

    python3 scripts/compose_podman.py COMPOSE_FILE SERVICE... --out DIR [--project NAME]
        [--image SERVICE=IMAGE ...]

Writes ``DIR/<service>.args`` (the arguments after ``podman run``, NUL-separated) for each SERVICE and
prints ``<service> <container name>`` lines; ``DIR/volumes`` lists the named volumes the containers use
(``<project>_<volume>``, as compose names them). scripts/docker_smoke.sh --compose runs
deploy/docker-compose.yml with it.

What the compose file says and the arguments do: ``image`` (or ``--image``), ``command``, ``environment``,
``secrets`` (file secrets, mounted read-only at ``/run/secrets/<name>``), ``volumes`` (binds relative
to the compose file; named volumes), ``tmpfs``, ``healthcheck``, ``stop_signal``, ``stop_grace_period``;
``${VAR}``, ``${VAR:-default}`` and ``${VAR-default}`` are taken from the environment. Every container runs
with ``--network host``: the ports are the host's, and every service name and network alias of the file
resolves to 127.0.0.1 (``--add-host``), so the services find each other by name as on a compose network.
Not carried over, by design: ``build`` (the image is built beforehand), ``ports`` (host network),
``restart`` (a crash must show), ``profiles`` (services are named on the command line), ``deploy``
(device reservations), ``depends_on`` (started in the order given), ``networks`` (aliases become host
names). Any other key is an error, so that a new key in the compose file is not silently dropped.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import sys
from pathlib import Path

import yaml

HANDLED = {"image", "command", "environment", "secrets", "volumes", "tmpfs", "healthcheck", "stop_signal",
           "stop_grace_period"}  # fmt: skip
DROPPED = {"build", "ports", "restart", "profiles", "deploy", "depends_on", "networks"}
_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?-)([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


def interpolate(value, env: dict[str, str]):
    """Compose's variable substitution over every string of ``value`` (``$$`` is a literal ``$``)."""
    if isinstance(value, str):
        def sub(m: re.Match) -> str:
            if m.group(0) == "$$":
                return "$"
            name = m.group(1) or m.group(4)
            if m.group(2) == ":-":
                return env.get(name) or m.group(3)
            if m.group(2) == "-":
                return env.get(name, m.group(3))
            return env.get(name, "")

        return _VAR.sub(sub, value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


def seconds(duration) -> int:
    """``20s``, ``1m30s``, ``90`` -> whole seconds (compose durations; podman's --stop-timeout takes seconds)."""
    if isinstance(duration, (int, float)):
        return int(duration)
    parts = re.fullmatch(r"(?:(\d+)h)?(?:(\d+)m)?(?:(\d+(?:\.\d+)?)s)?", str(duration).strip())
    if not parts or not any(parts.groups()):
        raise ValueError(f"not a duration: {duration!r}")
    h, m, s = parts.groups()
    return int(h or 0) * 3600 + int(m or 0) * 60 + int(float(s or 0))


def _environment(env) -> list[str]:
    if isinstance(env, dict):
        return [f"{k}={'' if v is None else v}" for k, v in env.items()]
    return list(env or [])


def host_names(compose: dict) -> list[str]:
    """Every service name and network alias of the file (they all live on 127.0.0.1 here)."""
    names: list[str] = []
    for name, svc in compose["services"].items():
        names.append(name)
        nets = svc.get("networks") or {}
        if isinstance(nets, dict):
            for net in nets.values():
                names += (net or {}).get("aliases", [])
    return list(dict.fromkeys(names))


def run_args(compose: dict, service: str, base: Path, project: str, image: str | None = None,
             ) -> tuple[str, list[str], list[str]]:  # fmt: skip
    """``(container name, podman run arguments, named volumes)`` for ``service``."""
    svc = compose["services"][service]
    unknown = set(svc) - HANDLED - DROPPED
    if unknown:
        raise ValueError(f"service {service}: no translation for {sorted(unknown)}")
    name = f"{project}-{service}-1"
    args = ["-d", "--name", name, "--network", "host"]
    args += [f"--add-host={h}:127.0.0.1" for h in host_names(compose)]
    args += ["--label", f"com.docker.compose.project={project}", "--label", f"com.docker.compose.service={service}"]
    for e in _environment(svc.get("environment")):
        args += ["-e", e]
    declared = compose.get("secrets") or {}
    for s in svc.get("secrets", []):
        source, target = (s, s) if isinstance(s, str) else (s["source"], s.get("target", s["source"]))
        if source not in declared or "file" not in declared[source]:
            raise ValueError(f"service {service}: secret {source!r} is not a declared file secret")
        path = (base / declared[source]["file"]).resolve()
        if not path.is_file():
            raise ValueError(f"service {service}: secret {source!r}: {path} does not exist")
        target = target if target.startswith("/") else f"/run/secrets/{target}"
        args += ["-v", f"{path}:{target}:ro"]
    volumes: list[str] = []
    for v in svc.get("volumes", []):
        if not isinstance(v, str):
            raise ValueError(f"service {service}: only the short volume syntax is translated: {v!r}")
        src, _, rest = v.partition(":")
        if src.startswith((".", "/", "~")):
            path = (base / Path(src).expanduser()).resolve()
            if not path.exists():
                raise ValueError(f"service {service}: volume source {path} does not exist")
            args += ["-v", f"{path}:{rest}"]
        else:
            if src not in (compose.get("volumes") or {}):
                raise ValueError(f"service {service}: volume {src!r} is not declared")
            volumes.append(f"{project}_{src}")
            args += ["-v", f"{project}_{src}:{rest}"]
    tmpfs = svc.get("tmpfs", [])
    for t in [tmpfs] if isinstance(tmpfs, str) else tmpfs:
        args += ["--tmpfs", t]
    hc = svc.get("healthcheck")
    if hc:
        if hc.get("disable"):
            args.append("--no-healthcheck")
        else:
            test = hc["test"]
            if isinstance(test, list) and test[:1] == ["NONE"]:
                args.append("--no-healthcheck")
            elif isinstance(test, list):
                # podman 4.3 splits a JSON array that starts with "CMD" at every space (its own arrays it
                # takes whole, prefixing CMD): give it the exec form without the keyword
                args += ["--health-cmd", json.dumps(test[1:] if test[0] == "CMD" else test)]
            else:
                args += ["--health-cmd", test]
            for key, flag in (("interval", "--health-interval"), ("timeout", "--health-timeout"),
                              ("start_period", "--health-start-period"), ("retries", "--health-retries")):  # fmt: skip
                if key in hc:
                    args += [flag, str(hc[key])]
    if "stop_signal" in svc:
        args += ["--stop-signal", str(svc["stop_signal"])]
    if "stop_grace_period" in svc:
        args += ["--stop-timeout", str(seconds(svc["stop_grace_period"]))]
    image = image or svc.get("image")
    if not image:
        raise ValueError(f"service {service}: no image")
    args.append(image)
    cmd = svc.get("command")
    if cmd is not None:
        args += shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]
    return name, args, volumes


def load(path: Path, env: dict[str, str] | None = None) -> dict:
    """The compose file, YAML merge keys resolved, variables substituted."""
    return interpolate(yaml.safe_load(path.read_text()), dict(os.environ) if env is None else env)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("compose_file", type=Path)
    p.add_argument("services", nargs="+")
    p.add_argument("--out", type=Path, required=True, help="folder for <service>.args and volumes")
    p.add_argument("--project", help="project name (default: the file's `name`, else its folder's name)")
    p.add_argument("--image", action="append", default=[], metavar="SERVICE=IMAGE", help="use IMAGE for SERVICE")
    args = p.parse_args(argv)
    compose = load(args.compose_file)
    project = args.project or compose.get("name") or args.compose_file.resolve().parent.name
    images = dict(i.split("=", 1) for i in args.image)
    args.out.mkdir(parents=True, exist_ok=True)
    all_volumes: list[str] = []
    try:
        for service in args.services:
            if service not in compose["services"]:
                raise ValueError(f"no service {service!r} in {args.compose_file}")
            name, run, volumes = run_args(compose, service, args.compose_file.resolve().parent, project,
                                          images.get(service))  # fmt: skip
            (args.out / f"{service}.args").write_bytes(b"\0".join(a.encode() for a in run) + b"\0")
            all_volumes += volumes
            print(service, name)
    except ValueError as e:
        print(f"compose_podman.py: {e}", file=sys.stderr)
        return 1
    (args.out / "volumes").write_text("".join(f"{v}\n" for v in dict.fromkeys(all_volumes)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
