"""Zenoh credentials and TLS trust, applied to a loaded config: secrets stay out of config files.

A router with `transport.auth.usrpwd` on accepts only clients that present a user and password
of its dictionary file, on every link (loopback included), so the vehicle's own nodes need
credentials too. A committed JSON5 file never holds a password: the client's password lives in
a credentials file (one line `user:password`, the format of zenoh's own dictionary file), given
to `apply_auth` by path; the deployment names that path (`[zenoh] credentials`), the ground
station tools take `--credentials`. See docs/deploy.md, "Ground station access".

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

__all__ = ["apply_auth", "read_credentials"]


def read_credentials(path: str | Path) -> tuple[str, str]:
    """(user, password) from a one-line `user:password` file; ConfigError naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the credentials file: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: the credentials file is not UTF-8 text") from None
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    if len(lines) != 1 or ":" not in lines[0]:
        raise ConfigError(f"{path}: expected one line `user:password`")
    user, _, password = lines[0].partition(":")
    if not user or not password:
        raise ConfigError(f"{path}: user and password must both be non-empty")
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
