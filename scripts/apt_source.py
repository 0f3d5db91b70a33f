#!/usr/bin/env python3
"""The Debian (or Ubuntu) archive this machine's apt uses: prints ``MIRROR SUITE`` for debootstrap.

    python3 scripts/apt_source.py [--etc /etc/apt] [--suite NAME] [--codename NAME]

Reads apt's sources the way apt does: ``sources.list`` and ``sources.list.d/*.list`` (one-line format,
``deb [options] URI SUITE COMPONENT...``) and ``sources.list.d/*.sources`` (deb822 stanzas with ``Types:``,
``URIs:``, ``Suites:``, ``Components:``, ``Enabled:``). Only ``deb`` entries with an http, https, ftp or
file URI count. The pick: the first entry for ``--suite`` when given, else for the host's release
(``--codename``, default ``VERSION_CODENAME`` of /etc/os-release), else the first entry whose suite is a
release (no ``-updates``, ``-security``, ``-backports``, ... suffix); entries with the ``main`` component
first. With ``--suite`` and no entry for it, the release's mirror is printed with that suite (one archive
holds every suite). Exit status 1 (and a message) when no entry fits. Standard library only: it runs on
the host before anything is installed (scripts/docker_smoke.sh calls it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NamedTuple

SCHEMES = ("http://", "https://", "ftp://", "file:")


class Entry(NamedTuple):
    uri: str
    suite: str
    components: tuple[str, ...]


def _entries(types, uris, suites, components) -> list[Entry]:
    if "deb" not in types:
        return []
    # a suite ending in / is a flat repository (no dists/): not something debootstrap can use
    return [Entry(u.rstrip("/"), s, tuple(components))
            for u in uris if u.startswith(SCHEMES) for s in suites if not s.endswith("/")]  # fmt: skip


def parse_one_line(text: str) -> list[Entry]:
    """``deb [arch=amd64 signed-by=...] URI SUITE COMPONENT...`` lines; comments and ``deb-src`` skipped."""
    out: list[Entry] = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        kind, _, rest = line.partition(" ")
        rest = rest.strip()
        if rest.startswith("["):  # options: [ key=value ... ], spaces allowed inside
            end = rest.find("]")
            if end < 0:
                continue
            rest = rest[end + 1 :]
        words = rest.split()
        if len(words) >= 2:
            out += _entries({kind}, words[:1], words[1:2], words[2:])
    return out


def parse_deb822(text: str) -> list[Entry]:
    """deb822 ``.sources`` stanzas (blank-line separated; ``#`` comment lines; continuation lines)."""
    out: list[Entry] = []
    for stanza in _stanzas(text):
        if stanza.get("enabled", "yes").strip().lower() in ("no", "false", "0"):
            continue
        out += _entries(set(stanza.get("types", "").split()), stanza.get("uris", "").split(),
                        stanza.get("suites", "").split(), stanza.get("components", "").split())  # fmt: skip
    return out


def _stanzas(text: str) -> list[dict[str, str]]:
    stanzas: list[dict[str, str]] = []
    cur: dict[str, str] = {}
    key = None
    for line in text.splitlines() + [""]:
        if line.startswith("#"):
            continue
        if not line.strip():
            if cur:
                stanzas.append(cur)
            cur, key = {}, None
        elif line[0] in " \t" and key is not None:  # continuation of the previous field
            cur[key] += " " + line.strip()
        elif ":" in line:
            key, _, value = line.partition(":")
            key = key.strip().lower()
            cur[key] = value.strip()
    return stanzas


def read_sources(etc: Path) -> list[Entry]:
    """Every entry in apt's order: sources.list, then sources.list.d/ by file name."""
    out: list[Entry] = []
    main = etc / "sources.list"
    if main.is_file():
        out += parse_one_line(main.read_text(errors="replace"))
    parts = etc / "sources.list.d"
    if parts.is_dir():
        for f in sorted(parts.iterdir()):
            if f.suffix == ".list" and f.is_file():
                out += parse_one_line(f.read_text(errors="replace"))
            elif f.suffix == ".sources" and f.is_file():
                out += parse_deb822(f.read_text(errors="replace"))
    return out


def host_codename(os_release: Path = Path("/etc/os-release")) -> str | None:
    try:
        for line in os_release.read_text().splitlines():
            key, _, value = line.partition("=")
            if key == "VERSION_CODENAME" and value.strip().strip("\"'"):
                return value.strip().strip("\"'")
    except OSError:
        pass
    return None


def is_release(suite: str) -> bool:
    """``bookworm`` or ``noble`` yes; ``bookworm-updates``, ``bookworm-security``, ``noble-backports`` no."""
    return "-" not in suite and "/" not in suite


def pick(entries: list[Entry], suite: str | None = None, codename: str | None = None) -> tuple[str, str]:
    """``(mirror, suite)`` for debootstrap (see the module docstring); ValueError when nothing fits."""
    ordered = sorted(entries, key=lambda e: "main" not in e.components)  # stable: apt's order otherwise
    for want in (suite, codename):
        if want:
            hit = next((e for e in ordered if e.suite == want), None)
            if hit:
                return hit.uri, suite or hit.suite
    release = next((e for e in ordered if is_release(e.suite)), None)
    if release is None:
        raise ValueError("no deb entry for a release suite in the apt sources")
    return release.uri, suite or release.suite


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--etc", type=Path, default=Path("/etc/apt"), help="apt's configuration folder")
    p.add_argument("--suite", help="the suite wanted (default: the host's release)")
    p.add_argument("--codename", help="the host's release (default: VERSION_CODENAME of /etc/os-release)")
    args = p.parse_args(argv)
    try:
        mirror, suite = pick(read_sources(args.etc), args.suite, args.codename or host_codename())
    except ValueError as e:
        print(f"apt_source.py: {e} ({args.etc}); give the mirror and suite explicitly", file=sys.stderr)
        return 1
    print(mirror, suite)
    return 0


if __name__ == "__main__":
    sys.exit(main())
