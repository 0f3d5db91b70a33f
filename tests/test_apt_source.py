"""scripts/apt_source.py: the mirror and suite for debootstrap, read from apt's own configuration."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# host names of the documentation ranges (RFC 2606): no real mirror is named in the repository
DEB822 = """\
Types: deb
# a comment inside the stanza
URIs: http://mirror.example.org/debian/
Suites: bookworm bookworm-updates
Components: main contrib
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: http://security.example.org/debian-security
Suites: bookworm-security
Components: main

Types: deb-src
URIs: http://src.example.org/debian
Suites: bookworm
Components: main
"""

ONE_LINE = """\
# deb http://commented.example.org/debian bookworm main
deb-src http://src.example.org/debian bookworm main
deb [arch=amd64 signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] https://one.example.org/debian trixie main non-free-firmware
deb http://one.example.org/debian trixie-updates main  # trailing comment
deb [ trusted=yes ] file:/srv/local-repo ./
"""


@pytest.fixture
def apt(script):
    return script("apt_source")


def write_etc(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def run_cli(etc: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "scripts" / "apt_source.py"), "--etc", str(etc), *args],
                          capture_output=True, text=True, timeout=30)  # fmt: skip


def test_deb822(apt):
    entries = apt.parse_deb822(DEB822)
    assert [(e.uri, e.suite) for e in entries] == [
        ("http://mirror.example.org/debian", "bookworm"),  # trailing slash dropped
        ("http://mirror.example.org/debian", "bookworm-updates"),
        ("http://security.example.org/debian-security", "bookworm-security"),
    ]  # deb-src skipped
    assert entries[0].components == ("main", "contrib")
    assert apt.pick(entries) == ("http://mirror.example.org/debian", "bookworm")
    # disabled stanzas, continuation lines, field names in any case
    text = "Types: deb\nEnabled: no\nURIs: http://off.example.org/debian\nSuites: bookworm\n\n" \
           "types: deb\nuris:\n http://cont.example.org/debian\nsuites: bookworm\ncomponents: main\n"
    assert [(e.uri, e.suite) for e in apt.parse_deb822(text)] == [("http://cont.example.org/debian", "bookworm")]


def test_one_line(apt):
    entries = apt.parse_one_line(ONE_LINE)
    assert [(e.uri, e.suite) for e in entries] == [
        ("https://one.example.org/debian", "trixie"),
        ("http://one.example.org/debian", "trixie-updates"),
    ]  # comments, deb-src and the flat file: repository (suite ./) skipped
    assert entries[0].components == ("main", "non-free-firmware")
    assert apt.pick(entries) == ("https://one.example.org/debian", "trixie")


def test_pick(apt):
    security_first = apt.parse_deb822(DEB822.split("\n\n")[1]) + apt.parse_deb822(DEB822)
    assert apt.pick(security_first) == ("http://mirror.example.org/debian", "bookworm")  # a release, not -security
    entries = apt.parse_one_line("deb http://third.example.org/repo nodistro extra\n") + apt.parse_deb822(DEB822)
    assert apt.pick(entries, codename="bookworm") == ("http://mirror.example.org/debian", "bookworm")
    assert apt.pick(entries)[0] == "http://mirror.example.org/debian"  # entries with main come first
    # a suite the sources do not list: the release's mirror, with that suite
    assert apt.pick(entries, suite="trixie", codename="bookworm") == ("http://mirror.example.org/debian", "trixie")
    assert apt.pick(entries, suite="bookworm-updates") == ("http://mirror.example.org/debian", "bookworm-updates")
    with pytest.raises(ValueError):
        apt.pick(apt.parse_deb822(DEB822.split("\n\n")[1]))  # only a -security suite
    with pytest.raises(ValueError):
        apt.pick([])


def test_read_sources_and_cli(tmp_path, apt):
    # apt's order: sources.list first, then sources.list.d/ by name; other suffixes ignored
    etc = write_etc(tmp_path / "apt", {
        "sources.list": "deb http://list.example.org/debian bookworm main\n",
        "sources.list.d/a.sources": DEB822,
        "sources.list.d/b.list": ONE_LINE,
        "sources.list.d/c.list.disabled": "deb http://disabled.example.org/debian bookworm main\n",
    })  # fmt: skip
    uris = [e.uri for e in apt.read_sources(etc)]
    assert uris[0] == "http://list.example.org/debian" and "http://disabled.example.org/debian" not in uris
    assert uris.index("http://mirror.example.org/debian") < uris.index("https://one.example.org/debian")
    out = run_cli(etc, "--codename", "trixie")
    assert out.returncode == 0 and out.stdout.split() == ["https://one.example.org/debian", "trixie"], out
    out = run_cli(etc, "--codename", "bookworm", "--suite", "sid")
    assert out.stdout.split() == ["http://list.example.org/debian", "sid"]
    empty = write_etc(tmp_path / "empty", {"sources.list.d/x.sources": DEB822.split("\n\n")[1]})
    out = run_cli(empty, "--codename", "bookworm")
    assert out.returncode == 1 and not out.stdout and "mirror and suite" in out.stderr


def test_host_codename(tmp_path, apt):
    (tmp_path / "os-release").write_text('PRETTY_NAME="Debian GNU/Linux 12 (bookworm)"\nVERSION_CODENAME=bookworm\n')
    assert apt.host_codename(tmp_path / "os-release") == "bookworm"
    assert apt.host_codename(tmp_path / "missing") is None


def test_docker_smoke_takes_the_mirror_from_apt():
    text = (REPO / "scripts" / "docker_smoke.sh").read_text()
    assert "scripts/apt_source.py" in text and "--mirror" in text and "--suite" in text
    assert "CRT6D_DEBIAN_MIRROR" in text and "CRT6D_DEBIAN_SUITE" in text
