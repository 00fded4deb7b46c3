"""Generated secrets for the ground-station link: a CA, the router's TLS certificate, passwords.

Three zenoh users, the ones deploy/zenoh/vehicle-router.json5's access control names: `vehicle`
(every node), `groundstation` (read-only: `ugv monitor`, `ugv record`) and `operator` (`ugv
estop`: it may put on ugv/*/operator/estop and read ugv/*/vehicle/status, nothing else).

Nothing here is committed: tests (and a bench that wants the secured topology) generate a fresh
set into a temporary directory, with random passwords and keys that live as long as the run. A
vehicle can use the same function once at install time (docs/deploy.md) or its own PKI.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

__all__ = ["Secrets", "check_host", "make_secrets"]

# A DNS label (RFC 1123): letters, digits, inner hyphens, 1-63 characters
_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")
_CN_MAX = 64  # X.509's upper bound on a common name (RFC 5280 ub-common-name)
MAX_DAYS = 36_500  # a century; far more overflowed the date (OverflowError)


@dataclass(frozen=True)
class Secrets:
    ca: Path  # the CA certificate: the ground station's trust root
    router_cert: Path
    router_key: Path
    users: Path  # the router's dictionary file (`user:password` lines)
    vehicle: Path  # the nodes' credentials file
    groundstation: Path  # the ground station's credentials file
    operator: Path  # the operator's credentials file (`ugv estop`)


def _write_private(path: Path, data: bytes) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return path


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def check_host(host: str) -> str:
    """`host` if it is an IP address or a DNS name the router can be reached at; ValueError else
    (an empty one failed in the certificate's common name, a traceback)."""
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    name = host[:-1] if host.endswith(".") else host
    if not (0 < len(name) <= 253 and all(_LABEL.fullmatch(label) for label in name.split("."))):
        raise ValueError(f"{host!r} is neither an IP address nor a DNS name (labels of letters, digits, '-')")
    return host


def make_secrets(
    out: str | Path, hosts: tuple[str, ...] = ("127.0.0.1", "localhost"), *, days: int = 2
) -> Secrets:
    """Write a CA, a router certificate for `hosts` (IP addresses or DNS names) and the three users;
    both certificates valid for `days` (1..MAX_DAYS: 0 wrote one that had expired at once)."""
    if not hosts:
        raise ValueError("no host: name the address(es) the router is reached at")
    for h in hosts:
        check_host(h)
    if not 1 <= days <= MAX_DAYS:
        raise ValueError(f"days must be within 1..{MAX_DAYS}, got {days}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    valid = (now - dt.timedelta(minutes=5), now + dt.timedelta(days=days))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("ugv-runtime ground-station CA")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .sign(ca_key, hashes.SHA256())
    )
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        # A name too long for a common name is in the SAN below all the same, where TLS clients look
        .subject_name(_name(hosts[0] if len(hosts[0]) <= _CN_MAX else "ugv-runtime router"))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    (out / "ca.pem").write_bytes(ca.public_bytes(pem))
    (out / "router.pem").write_bytes(cert.public_bytes(pem))
    key_bytes = key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    _write_private(out / "router.key", key_bytes)
    users = {name: secrets.token_urlsafe(18) for name in ("vehicle", "groundstation", "operator")}
    _write_private(out / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items()).encode())
    for user, password in users.items():
        _write_private(out / f"{user}.credentials", f"{user}:{password}\n".encode())
    return Secrets(
        out / "ca.pem",
        out / "router.pem",
        out / "router.key",
        out / "users.txt",
        out / "vehicle.credentials",
        out / "groundstation.credentials",
        out / "operator.credentials",
    )


def write_secured_router(base: str | Path, secrets_: Secrets, listen: list[str], path: str | Path) -> Path:
    """The vehicle router's JSON5 file with these secrets' paths and `listen` endpoints, at `path`.

    For tests and benches: the access-control block and everything else stay the shipped file's
    (a textual substitution of its install paths, checked by loading the result).
    """
    import json

    from runtime.bus.session import load_config
    from runtime.errors import ConfigError

    text = Path(base).read_text()
    subs = {
        "/etc/ugv/zenoh/users.txt": secrets_.users,
        "/etc/ugv/zenoh/router.pem": secrets_.router_cert,
        "/etc/ugv/zenoh/router.key": secrets_.router_key,
    }
    for old, new in subs.items():
        if f'"{old}"' not in text:
            raise ConfigError(f"{base}: expected the install path {old}")
        text = text.replace(f'"{old}"', json.dumps(str(new)))
    path = Path(path)
    path.write_text(text)
    load_config(path, listen=listen)  # zenoh parses it; the caller passes `listen` when opening
    return path
