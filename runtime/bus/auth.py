"""Zenoh credentials and TLS trust, applied to a loaded config: secrets stay out of config files.

A router with `transport.auth.usrpwd` on accepts only clients that present a user and password
of its dictionary file, on every link (loopback included), so the vehicle's own nodes need
credentials too. A committed JSON5 file never holds a password: the client's password lives in
a credentials file (one line `user:password`, the format of zenoh's own dictionary file), given
to `apply_auth` by path; the deployment names that path (`[zenoh] credentials`), the ground
station tools take `--credentials`. See docs/deploy.md, "Ground station access".

One reader of that format, `read_dictionary`, reads a file as zenoh 1.x reads a dictionary, and
refuses what zenoh refuses (a `#` comment line included: zenoh has no comments, and refuses the
whole file); `read_credentials` reads the credentials file with it, so that a node's credentials
file, which is also its dictionary, never opens here and then stops its session.

The vehicle's nodes are peers that link to each other directly (deploy/zenoh/node.json5). usrpwd
is checked by the side that accepts a link, against its dictionary; so a peer given credentials
also takes its own credentials file as its dictionary (the file's one `user:password` line is the
dictionary format), unless its config names one: a node then accepts links only from processes
that hold the vehicle's password, i.e. the other nodes, and the router checks everyone else.

Checked with eclipse-zenoh 1.10.2: a client with usrpwd set cannot connect to a router without
auth, so credentials are applied only when given; two peers with credentials but no dictionary
fail to link (and their samples then never meet: the router does not relay between peers); a TLS
root CA in a client's config costs nothing on tcp links (it is read when a tls link is opened).
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import zenoh

from runtime.bus.session import config_value
from runtime.errors import ConfigError

__all__ = ["apply_auth", "check_private", "read_credentials", "read_dictionary"]


# What zenoh trims off a dictionary line and off its user and password: Rust's `str::trim`, i.e.
# Unicode White_Space. Python's str.strip() also strips U+001C..U+001F, which zenoh keeps.
_ZENOH_WHITESPACE = (
    "\t\n\v\f\r \x85\xa0\u1680" + "".join(map(chr, range(0x2000, 0x200B))) + "\u2028\u2029\u202f\u205f\u3000"
)


def _dictionary_lines(path: Path, text: str, why: str) -> list[tuple[int, str, str]]:
    """(line number, user, password) of each non-blank line of `text`, a usrpwd dictionary read as
    zenoh 1.x reads one (usrpwd.rs `from_config`, checked with 1.10.2): lines split at '\n' only,
    each trimmed and split at its first ':', user and password trimmed and both non-empty. Any other
    line makes zenoh refuse the whole file: a ConfigError naming `path` and the line, then `why`."""
    entries = []
    for number, raw in enumerate(text.split("\n"), 1):
        line = raw.strip(_ZENOH_WHITESPACE)
        if not line:
            continue
        user, sep, password = line.partition(":")
        user, password = user.strip(_ZENOH_WHITESPACE), password.strip(_ZENOH_WHITESPACE)
        if not sep or not user or not password:
            comment = " (a # comment is no such line: remove it)" if line.startswith("#") else ""
            raise ConfigError(f"{path}: line {number} is not `user:password`{comment}{why}")
        entries.append((number, user, password))
    return entries


def _utf8(path: Path, what: str) -> str:
    """The text of `what` (a file) as zenoh reads it, or a ConfigError naming it: unreadable, or not
    UTF-8. Bytes decoded, not read_text, whose universal newlines would split a line at a lone '\r'
    where zenoh does not."""
    try:
        return path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {what}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: {what} is not UTF-8 text, which zenoh refuses") from None


def read_dictionary(path: str | Path) -> dict[str, str]:
    """A usrpwd dictionary (`transport.auth.usrpwd.dictionary_file`) as zenoh reads it: each
    non-blank line `user:password`, a later line of a user replacing an earlier one; anything else,
    a `#` comment included, a ConfigError naming the file and line, as zenoh refuses the file."""
    path = Path(path)
    lines = _dictionary_lines(path, _utf8(path, "the dictionary"), ", and zenoh refuses the file")
    return {user: password for _, user, password in lines}


def read_credentials(path: str | Path) -> tuple[str, str]:
    """(user, password) from a credentials file: one line `user:password`, read as zenoh reads a
    dictionary (a peer's credentials file is its own dictionary: apply_auth), user and password
    trimmed as zenoh trims them there. A ConfigError naming the file (and the line zenoh would
    refuse, a `#` comment too) for anything else."""
    path = Path(path)
    text = _utf8(path, "the credentials file")
    why = (
        ": a credentials file is one such line, in the format of zenoh's usrpwd dictionary, which a"
        " node's credentials file also is (zenoh would refuse it, and the node's session not open)"
    )
    entries = _dictionary_lines(path, text, why)
    if len(entries) != 1:
        found = f"lines {', '.join(str(n) for n, _, _ in entries)}" if entries else "none"
        raise ConfigError(f"{path}: expected one line `user:password`, found {found}")
    _, user, password = entries[0]
    return user, password


def check_private(path: str | Path) -> None:
    """Refuse a credentials file readable by group or others (a password on a shared machine);
    ConfigError naming the file, also when it is missing or unreadable."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the credentials file: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{path}: readable by group/others (mode {oct(mode & 0o777)}); chmod 600 it")


def apply_auth(
    cfg: zenoh.Config,
    *,
    credentials: str | Path | None = None,
    tls_root_ca: str | Path | None = None,
    source: str = "<config>",
) -> zenoh.Config:
    """Insert the user/password of `credentials` and the CA that signs the router's certificate.

    A peer's config also gets `credentials` as its dictionary (see the module's docstring).

    Returns `cfg` (changed in place). Nothing is inserted for an argument that is None.
    """
    updates: list[tuple[str, str]] = []
    if credentials is not None:
        check_private(credentials)
        user, password = read_credentials(credentials)
        updates += [("transport/auth/usrpwd/user", user), ("transport/auth/usrpwd/password", password)]
        dictionary = "transport/auth/usrpwd/dictionary_file"
        if config_value(cfg, "mode") == "peer" and not config_value(cfg, dictionary):
            updates.append((dictionary, str(Path(credentials).resolve())))
    if tls_root_ca is not None:
        ca = Path(tls_root_ca)
        if not ca.is_file():
            raise ConfigError(f"{ca}: no such TLS root certificate")
        updates.append(("transport/link/tls/root_ca_certificate", str(ca.resolve())))
    for key, value in updates:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:  # the message would not contain the password: zenoh names the key
            raise ConfigError(f"{source}: zenoh refused {key}: {exc}") from exc
    return cfg
