"""`att certs --out DIR [--hosts ...]`: a development CA and the server and client certificates it signs, in the
one folder every service's ``--server-tls-dir`` reads (services/common/security.py).

ca.pem / ca.key (the key only signs; no server needs it), server.pem / server.key (SANs: an IP SAN for each IP
host, a DNS SAN for each name), client.pem / client.key (what a service presents on its outbound hops, and what
a robot presents under mutual TLS). Keys are ECDSA P-256, written readable by their owner only. For a lab, not
for the internet: whoever holds ca.key can mint certificates every service trusts.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from att_wire.options import add_dataclass_arguments, comma_list, dataclass_from_args

DEFAULT_HOSTS = ("127.0.0.1", "localhost", "gateway", "embedding", "scoring", "router", "policy")
FILES = ("ca.pem", "ca.key", "server.pem", "server.key", "client.pem", "client.key")
CLIENT_NAME = "att-client"


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "Act, Think or Abstain (development)"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def check_hosts(hosts: Sequence[str]) -> tuple[str, ...]:
    cleaned = tuple(h.strip() for h in hosts if h.strip())
    if not cleaned:
        raise ValueError("hosts: at least one host name or IP address is needed")
    for host in cleaned:
        try:
            ipaddress.ip_address(host)
        except ValueError:
            label_ok = all(part and len(part) <= 63 for part in host.split("."))
            if not label_ok or len(host) > 253 or not all(c.isalnum() or c in ".-*" for c in host):
                raise ValueError(f"hosts: {host!r} is neither an IP address nor a DNS name") from None
    return cleaned


def _certificate(
    subject: x509.Name,
    key: ec.EllipticCurvePrivateKey,
    issuer: x509.Name,
    issuer_key: ec.EllipticCurvePrivateKey,
    days: int,
    extensions: Sequence[tuple[x509.ExtensionType, bool]],
) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # a little slack for clocks a bit behind
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    for extension, critical in extensions:
        builder = builder.add_extension(extension, critical=critical)
    return builder.sign(issuer_key, hashes.SHA256())


def _write(path: Path, data: bytes, private: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(path, flags, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        if private:
            os.fchmod(f.fileno(), 0o600)  # also when the file existed (--force) with a wider mode
        f.write(data)


def make_certificates(
    out: str | Path, hosts: Sequence[str] = DEFAULT_HOSTS, *, days: int = 365, force: bool = False
) -> dict[str, Path]:
    """Writes ca, server and client certificates and keys into ``out`` (created if missing); refuses to replace
    any of them unless ``force``. Returns file name -> path."""
    hosts = check_hosts(hosts)
    if days < 1:
        raise ValueError(f"days: must be >= 1, got {days}")
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"out: {folder} exists and is not a directory")
    existing = [name for name in FILES if (folder / name).exists()]
    if existing and not force:
        raise FileExistsError(
            f"out: {folder} already holds {', '.join(existing)}; pass --force to replace them"
        )
    folder.mkdir(parents=True, exist_ok=True)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("att development CA")
    ca = _certificate(
        ca_name,
        ca_key,
        ca_name,
        ca_key,
        days,
        [
            (x509.BasicConstraints(ca=True, path_length=0), True),
            (x509.KeyUsage(False, False, False, False, False, True, True, False, False), True),
        ],
    )
    leaf_usage = x509.KeyUsage(True, False, True, False, False, False, False, False, False)
    authority = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key())
    server_key = ec.generate_private_key(ec.SECP256R1())
    server = _certificate(
        _name(hosts[0]),
        server_key,
        ca_name,
        ca_key,
        days,
        [
            (x509.BasicConstraints(ca=False, path_length=None), True),
            (leaf_usage, True),
            (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False),
            (x509.SubjectAlternativeName([_san(h) for h in hosts]), False),
            (authority, False),
        ],
    )
    client_key = ec.generate_private_key(ec.SECP256R1())
    client = _certificate(
        _name(CLIENT_NAME),
        client_key,
        ca_name,
        ca_key,
        days,
        [
            (x509.BasicConstraints(ca=False, path_length=None), True),
            (leaf_usage, True),
            (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), False),
            (authority, False),
        ],
    )
    pem = serialization.Encoding.PEM
    written: dict[str, Path] = {}
    for stem, cert, key in (
        ("ca", ca, ca_key),
        ("server", server, server_key),
        ("client", client, client_key),
    ):
        key_bytes = key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
        _write(folder / f"{stem}.key", key_bytes, private=True)
        _write(folder / f"{stem}.pem", cert.public_bytes(pem), private=False)
        written[f"{stem}.pem"], written[f"{stem}.key"] = folder / f"{stem}.pem", folder / f"{stem}.key"
    return written


@dataclass(frozen=True)
class CertsOptions:
    """`att certs`: where the certificates go and whom the server certificate names."""

    out: str = field(metadata={"help": "folder to write ca.pem, server.pem, client.pem and keys to"})
    hosts: tuple[str, ...] = field(
        default=DEFAULT_HOSTS,
        metadata={
            "help": "comma-separated names and IP addresses the server certificate is valid for",
            **comma_list(),
        },
    )
    days: int = field(default=365, metadata={"help": "validity in days"})
    force: bool = field(default=False, metadata={"help": "replace certificates already in --out"})


def main(args: argparse.Namespace) -> int:
    try:
        options = dataclass_from_args(CertsOptions, args)
        written = make_certificates(options.out, options.hosts, days=options.days, force=options.force)
    except (ValueError, FileExistsError, OSError) as exc:
        print(f"att certs: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {', '.join(written)} to {options.out} (server names: {','.join(options.hosts)}); "
        f"serve with --server-tls-dir {options.out}",
        file=sys.stderr,
    )
    return 0


def register(subparsers: Any) -> None:
    """Adds `att certs`."""
    parser = subparsers.add_parser(
        "certs",
        help="write a development CA and server / client certificates (for --server-tls-dir)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_arguments(parser, CertsOptions)
    parser.set_defaults(func=main)
