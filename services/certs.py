"""Certificates for Zenoh's mutual TLS between hosts: a CA and one key and certificate per identity.

    python -m services.certs --topology topologies/three-hosts.toml --out certs/

An identity is a router (``router-<n>``, the n-th host of the topology, its address in the certificate so clients
verify whom they reach) or a service role (``sim``, ``policy``, ...: the name the routers' access control matches,
services.zenoh_config). Keys are EC P-256, certificates last 30 days. The folder is written with mode 0700 and
must never be committed (``certs/`` and ``runs/`` are git-ignored); a stack flown with ``--topology`` makes a fresh
CA for its run and removes the keys when it stops.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import secrets
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from .mavlink_signing import write_key
from .topology import Topology, TopologyError, load

VALID_DAYS = 30
ROLES = ("sim", "perception", "policy", "flight_control", "recorder", "driver")
"""The service identities a topology's PKI holds (the driver: run_stack, sweep, dual_eval's own session)."""


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "aion stack"), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


def _write_secret(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def make_pki(out: Path, identities: dict[str, list[str]]) -> Path:
    """A CA (``ca.pem``; its key ``ca.key``) and ``<identity>.pem`` / ``<identity>.key`` for each identity, with its
    IP addresses as subject alternative names; and Zenoh's user/password layer on top: ``<identity>.password`` each
    and ``users.txt`` (every identity's, the routers' dictionary); ``mavlink.key``, the vehicle link's MAVLink 2
    signing key. Returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    now = dt.datetime.now(dt.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("aion stack CA")).issuer_name(_name("aion stack CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write_key(out / "ca.key", ca_key)
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for cn, addresses in identities.items():
        key = ec.generate_private_key(ec.SECP256R1())
        sans = [x509.DNSName(cn.replace("_", "-"))] + [x509.IPAddress(ipaddress.ip_address(a)) for a in addresses]
        cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_key(out / f"{cn}.key", key)
        (out / f"{cn}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    passwords = {cn: secrets.token_urlsafe(24) for cn in identities}
    for cn, pw in passwords.items():
        _write_secret(out / f"{cn}.password", pw + "\n")
    _write_secret(out / "users.txt", "".join(f"{cn}:{pw}\n" for cn, pw in passwords.items()))
    write_key(out / "mavlink.key")  # the vehicle link's MAVLink 2 signing key, shared by the sim and flight control
    return out


def topology_identities(topology: Topology) -> dict[str, list[str]]:
    """Every identity a topology's stack uses, with the address it is reached at (the driver's and the recorder's:
    the bridge's, in the root namespace)."""
    ids = {f"router-{i + 1}": [h.address] for i, h in enumerate(topology.hosts)}
    for role in ROLES:
        ids[role] = [next((h.address for h in topology.hosts if role in h.services), topology.bridge_address)]
    return ids


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.certs", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--topology", type=Path, required=True, help="the topology whose hosts and services get certificates")
    ap.add_argument("--out", type=Path, default=Path("certs"), help="folder for the CA and the keys (default %(default)s; git-ignored)")
    args = ap.parse_args(argv)
    try:
        topology = load(args.topology)
    except TopologyError as e:
        ap.error(str(e))
    ids = topology_identities(topology)
    make_pki(args.out, ids)
    print(f"wrote {args.out}/ca.pem and a key, certificate and password for each of {', '.join(ids)}, and users.txt (the routers' "
          "dictionary); keys and passwords mode 0600: never commit them")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
