"""``caws certs DIR``: a test certificate authority plus per-host and per-role certificates.

Why: routers on different hosts authenticate each other with mutual TLS, and every process of
the stack authenticates to its own host's router with a certificate whose common name is its
*role* (``follower``, ``vcu``, ``operator``, …). The access-control rules (see
:mod:`bridge.net.session`) are written against those common names, so a role is exactly a
certificate. This command makes a complete, self-consistent test set with ``openssl`` (no Python
crypto package is needed); for production, issue the same names from your own CA.

Layout written (keys are mode 0600)::

    DIR/ca.crt  DIR/ca.key                 the test CA (keep ca.key off the robots)
    DIR/hosts/<host>.crt|.key              a router's identity, CN = host-<host>,
                                           SAN = DNS:<host>, DNS:localhost, IP:127.0.0.1, its --host IPs
    DIR/roles/<role>.crt|.key              a process identity, CN = <role>, same SANs as 127.0.0.1
    DIR/caws-pki.json                      which hosts (and whether a vehicle host) and roles exist

The JSON file is what ``caws launch --tls DIR`` reads to build the access-control subjects.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.errors import ConfigError

HELP = "make a test CA and per-host / per-role TLS certificates for multi-host zenoh (mutual TLS)"
log = logging.getLogger("caws.certs")

#: Roles a stack uses: one per node kind plus the human operator's tools.
DEFAULT_ROLES = ("sim", "vcu", "planner", "follower", "bridge", "operator", "observer")
#: Common-name prefix of router (host) certificates, so no role can be mistaken for a host.
HOST_CN_PREFIX = "host-"
MANIFEST = "caws-pki.json"
DAYS = 825
_NAME = re.compile(r"^[a-z0-9][a-z0-9-]{0,40}$")


@dataclass(frozen=True)
class HostSpec:
    """A host of the deployment: its name, its addresses, and whether it runs the VCU."""

    name: str
    addresses: tuple[str, ...]
    vehicle: bool = False

    @property
    def cn(self) -> str:
        return HOST_CN_PREFIX + self.name


def parse_host(text: str) -> HostSpec:
    """``vehicle=10.0.0.1[,10.0.0.9][:vehicle]`` → HostSpec. Pure.

    The ``:vehicle`` suffix marks a host whose processes may write the CAN bus keys.

    :raises ConfigError: a bad name or address (one line with the expected form).
    """
    raw, _, flag = text.partition(":")
    name, sep, addrs = raw.partition("=")
    form = "use NAME=IP[,IP...][:vehicle], e.g. --host vehicle=10.0.0.1:vehicle"
    if not sep or not _NAME.match(name):
        raise ConfigError(f"--host {text!r}: host names are lower-case letters, digits and '-'; {form}")
    if flag not in ("", "vehicle"):
        raise ConfigError(f"--host {text!r}: unknown suffix {flag!r}; {form}")
    out = []
    for a in (x.strip() for x in addrs.split(",") if x.strip()):
        try:
            out.append(str(ipaddress.ip_address(a)))
        except ValueError:
            raise ConfigError(f"--host {text!r}: {a!r} is not an IP address; {form}") from None
    return HostSpec(name, tuple(out), flag == "vehicle")


def _openssl() -> str:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("openssl not found; install it (apt-get install openssl) and run caws certs again")
    return exe


def _run(argv: list[str]) -> None:
    res = subprocess.run(argv, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        last = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise ConfigError(f"openssl failed ({' '.join(argv[1:3])}): {last}")


def _key_and_csr(openssl: str, key: Path, csr: Path, cn: str) -> None:
    _run([openssl, "req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
          "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={cn}"])
    os.chmod(key, 0o600)


def _sign(openssl: str, out: Path, csr: Path, ca: Path, sans: list[str]) -> None:
    with tempfile.NamedTemporaryFile("w", suffix=".cnf", delete=False) as ext:
        ext.write("basicConstraints=critical,CA:FALSE\n"
                  "keyUsage=critical,digitalSignature,keyEncipherment\n"
                  "extendedKeyUsage=serverAuth,clientAuth\n"
                  f"subjectAltName={','.join(sans)}\n")
    try:
        _run([openssl, "x509", "-req", "-in", str(csr), "-CA", str(ca / "ca.crt"), "-CAkey", str(ca / "ca.key"),
              "-CAcreateserial", "-days", str(DAYS), "-sha256", "-out", str(out), "-extfile", ext.name])
    finally:
        os.unlink(ext.name)
    csr.unlink()


def _sans(name: str, addresses: tuple[str, ...]) -> list[str]:
    return [f"DNS:{name}", "DNS:localhost", "IP:127.0.0.1", *(f"IP:{a}" for a in addresses if a != "127.0.0.1")]


def make_pki(out: Path, hosts: list[HostSpec], roles: tuple[str, ...] = DEFAULT_ROLES) -> dict[str, Any]:
    """Write the CA, host and role certificates under ``out``; return the manifest.

    An existing CA in ``out`` is reused (so hosts can be added later); existing leaf files are
    replaced.
    """
    openssl = _openssl()
    for r in roles:
        if not _NAME.match(r):
            raise ConfigError(f"--roles: {r!r} is not a valid role name (lower-case letters, digits, '-')")
    (out / "hosts").mkdir(parents=True, exist_ok=True)
    (out / "roles").mkdir(parents=True, exist_ok=True)
    if not (out / "ca.crt").exists():
        _run([openssl, "req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
              "-nodes", "-keyout", str(out / "ca.key"), "-out", str(out / "ca.crt"), "-days", str(DAYS),
              "-subj", "/CN=caws-test-ca", "-addext", "basicConstraints=critical,CA:TRUE",
              "-addext", "keyUsage=critical,keyCertSign,cRLSign"])
        os.chmod(out / "ca.key", 0o600)
    for h in hosts:
        leaf = out / "hosts" / h.name
        _key_and_csr(openssl, leaf.with_suffix(".key"), leaf.with_suffix(".csr"), h.cn)
        _sign(openssl, leaf.with_suffix(".crt"), leaf.with_suffix(".csr"), out, _sans(h.name, h.addresses))
    for r in roles:
        _key_and_csr(openssl, out / "roles" / f"{r}.key", out / "roles" / f"{r}.csr", r)
        _sign(openssl, out / "roles" / f"{r}.crt", out / "roles" / f"{r}.csr", out, _sans(r, ()))
    old = load_manifest(out, missing_ok=True)
    known: dict[str, dict[str, Any]] = {str(h["name"]): h for h in old.get("hosts", [])} if old else {}
    for h in hosts:
        known[h.name] = {"name": h.name, "cn": h.cn, "addresses": list(h.addresses), "vehicle": h.vehicle}
    old_roles: list[str] = list(old.get("roles", [])) if old else []
    manifest: dict[str, Any] = {
        "hosts": [known[name] for name in sorted(known)],
        "roles": sorted(set(roles) | set(old_roles)),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return manifest


def load_manifest(pki: Path, *, missing_ok: bool = False) -> dict[str, Any] | None:
    """The ``caws-pki.json`` of a certificate directory.

    :raises ConfigError: it is missing (unless ``missing_ok``) or not valid JSON.
    """
    path = pki / MANIFEST
    if not path.exists():
        if missing_ok:
            return None
        raise ConfigError(f"{path} not found; make the certificates with `caws certs {pki} --host NAME=IP ...`")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not readable JSON ({exc}); re-run caws certs") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a caws certs manifest; re-run caws certs")
    return data


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", help="output directory (created; an existing CA in it is reused)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME=IP[,IP][:vehicle]",
                        help="a host and its addresses; ':vehicle' marks the host that may write the CAN "
                             "keys (repeat per host)")
    parser.add_argument("--roles", default=",".join(DEFAULT_ROLES),
                        help=f"comma-separated role certificates to make (default {','.join(DEFAULT_ROLES)})")


def run(args: argparse.Namespace) -> int:
    hosts = [parse_host(h) for h in args.host]
    if not hosts:
        raise ConfigError("give at least one --host NAME=IP, e.g. --host vehicle=10.0.0.1:vehicle "
                          "--host offboard=10.0.0.2")
    roles = tuple(r.strip() for r in args.roles.split(",") if r.strip())
    out = Path(args.dir)
    manifest = make_pki(out, hosts, roles)
    print(f"caws certs: CA {out / 'ca.crt'}; hosts "
          + ", ".join(f"{h['name']} (CN {h['cn']}{', vehicle' if h['vehicle'] else ''})"
                      for h in manifest["hosts"])
          + f"; roles {', '.join(manifest['roles'])}", file=sys.stderr)
    return 0
