"""Demo PKI and secure Zenoh configs: ``python -m services.security.certs OUTDIR``.

Makes a local certificate authority and one certificate per bus identity (CN = identity, SAN
localhost and 127.0.0.1) with the ``openssl`` command line, then renders the template
``deploy/zenoh/secure/peer-tls.json5`` into ``OUTDIR/<identity>.json5``: that identity's certificate,
absolute paths, and the access-control policy of ``acl.json5``. OUTDIR holds private keys: keep it
out of git (``out/`` is ignored).
"""
from __future__ import annotations

import argparse
import json
import ipaddress
import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import json5

from shared.core.errors import InputError

SECURE_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "secure"
IDENTITIES = ("controller", "plant", "config_api", "client")
TEMPLATE_IDENTITY = "IDENTITY"  # in the template's certificate file names
CERT_DAYS = 365
COMMON_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
TLS_PATH_FIELDS = ("root_ca_certificate", "listen_certificate", "listen_private_key",
                   "connect_certificate", "connect_private_key")

# CA: may sign leaf certificates only. Leaf: a peer both accepts (server) and opens (client) links.
OPENSSL_CONFIG = """\
[req]
distinguished_name = dn
prompt = no
[dn]
[ca_ext]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
[leaf_ext]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth, clientAuth
subjectAltName = DNS:localhost, IP:127.0.0.1
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
"""
NEW_EC_KEY = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


@dataclass(frozen=True)
class CertPair:
    certificate: Path
    private_key: Path


def _openssl(args: list[str], workdir: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise InputError("certs", "the openssl command is not on PATH")
    done = subprocess.run([exe, *args], cwd=workdir, capture_output=True, text=True)
    if done.returncode != 0:
        raise InputError(f"certs: openssl {args[0]}", done.stderr.strip() or f"exit code {done.returncode}")


def _check_name(common_name: str) -> str:
    if not isinstance(common_name, str) or not COMMON_NAME.fullmatch(common_name):
        raise InputError("certs common name", f"{common_name!r} must be 1 to 64 characters from A-Z a-z 0-9 _ -")
    return common_name


def _check_days(days: int) -> int:
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 36500:
        raise InputError("certs days", f"{days!r} must be a whole number of days in 1..36500")
    return days


def make_ca(outdir: Path, common_name: str = "mrrctl demo CA", days: int = CERT_DAYS) -> CertPair:
    """A new self-signed CA, written to ``outdir/ca.pem`` and ``outdir/ca-key.pem``."""
    _check_days(days)
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    pair = CertPair(outdir / "ca.pem", outdir / "ca-key.pem")
    with tempfile.TemporaryDirectory() as tmp:
        cnf = Path(tmp) / "openssl.cnf"
        cnf.write_text(OPENSSL_CONFIG)
        _openssl(["req", "-x509", "-new", *NEW_EC_KEY, "-config", str(cnf), "-extensions", "ca_ext",
                  "-subj", f"/CN={common_name}", "-days", str(days), "-sha256",
                  "-keyout", str(pair.private_key), "-out", str(pair.certificate)], Path(tmp))
    os.chmod(pair.private_key, 0o600)
    return pair


def issue_certificate(ca: CertPair, outdir: Path, common_name: str, days: int = CERT_DAYS,
                      addresses: tuple[str, ...] = ()) -> CertPair:
    """A certificate for ``common_name`` signed by ``ca``: ``outdir/<cn>.pem`` and ``outdir/<cn>-key.pem``;
    valid for localhost, 127.0.0.1 and the IP ``addresses`` (e.g. a router's on another host)."""
    _check_name(common_name)
    for a in addresses:
        try:
            ipaddress.ip_address(a)
        except ValueError:
            raise InputError("certs addresses", f"{a!r} is not an IP address") from None
    config = OPENSSL_CONFIG.replace("IP:127.0.0.1", ", ".join(["IP:127.0.0.1", *(f"IP:{a}" for a in addresses)]))
    _check_days(days)
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    pair = CertPair(outdir / f"{common_name}.pem", outdir / f"{common_name}-key.pem")
    with tempfile.TemporaryDirectory() as tmp:
        cnf, csr = Path(tmp) / "openssl.cnf", Path(tmp) / "request.csr"
        cnf.write_text(config)
        _openssl(["req", "-new", *NEW_EC_KEY, "-config", str(cnf), "-subj", f"/CN={common_name}",
                  "-keyout", str(pair.private_key), "-out", str(csr)], Path(tmp))
        _openssl(["x509", "-req", "-in", str(csr), "-CA", str(ca.certificate), "-CAkey", str(ca.private_key),
                  "-set_serial", f"0x{secrets.randbits(120):x}", "-days", str(days), "-sha256",
                  "-extfile", str(cnf), "-extensions", "leaf_ext", "-out", str(pair.certificate)], Path(tmp))
    os.chmod(pair.private_key, 0o600)
    return pair


def render_config(identity: str, certdir: Path) -> dict:
    """The session config of ``identity``: the template with its certificates in ``certdir`` and the ACL."""
    if identity not in IDENTITIES:
        raise InputError("secure config identity", f"unknown {identity!r}; known: {list(IDENTITIES)}")
    config = json5.loads((SECURE_DIR / "peer-tls.json5").read_text())
    tls = config["transport"]["link"]["tls"]
    for name in TLS_PATH_FIELDS:
        tls[name] = str(Path(certdir).resolve() / tls[name].replace(TEMPLATE_IDENTITY, identity))
    config["access_control"] = json5.loads((SECURE_DIR / "acl.json5").read_text())["access_control"]
    return config


def make_demo_pki(outdir: Path, days: int = CERT_DAYS) -> dict[str, Path]:
    """CA, one certificate per identity and the rendered configs in ``outdir``; identity -> config path."""
    outdir = Path(outdir).resolve()
    ca = make_ca(outdir, days=days)
    configs = {}
    for identity in IDENTITIES:
        issue_certificate(ca, outdir, identity, days)
        config = render_config(identity, outdir)
        path = outdir / f"{identity}.json5"
        path.write_text(f"// generated by services/security/certs.py for {identity} from deploy/zenoh/secure/"
                        "peer-tls.json5 and acl.json5; do not edit\n" + json.dumps(config, indent=2) + "\n")
        configs[identity] = path
    return configs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.security.certs", description=__doc__.splitlines()[0])
    parser.add_argument("outdir", type=Path, help="folder for the CA, certificates, keys and configs")
    parser.add_argument("--days", type=int, default=CERT_DAYS, help="certificate validity in days")
    args = parser.parse_args(argv)
    try:
        configs = make_demo_pki(args.outdir, args.days)
    except InputError as e:
        print(f"certs: error: {e}", file=sys.stderr)
        return 2
    for identity, path in configs.items():
        print(f"{identity}: MRRCTL_ZENOH_CONFIG={path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
