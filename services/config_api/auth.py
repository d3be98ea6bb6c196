"""Bearer tokens of the config_api: where they live, how the server checks them and how clients send them.

The secret comes from the environment (``MRRCTL_TOKEN``) or a file (``MRRCTL_TOKEN_FILE``, default
``~/.config/mrrctl/token``, mode 0600). Each non-empty line of the file (or the variable) is a token,
``NAME:SECRET`` or a bare ``SECRET`` (named ``default``); the name is what the deployment history
records as ``requested_by``. No token configured: the server, bound to the loopback only, lets local
processes change things as ``local``.
"""
from __future__ import annotations

import hmac
import ipaddress
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from shared.core.errors import InputError

TOKEN_ENV = "MRRCTL_TOKEN"
TOKEN_FILE_ENV = "MRRCTL_TOKEN_FILE"
LOCAL = "local"  # requested_by without a configured token
_NAME_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.@-")


@dataclass(frozen=True)
class Tokens:
    """(name, secret) pairs; empty: none configured. ``source`` says where they came from."""

    pairs: tuple[tuple[str, bytes], ...]
    source: str

    def name_of(self, secret: str) -> str | None:
        """The name of the token with this secret, comparing every one in constant time."""
        offered, found = secret.encode(), None
        for name, known in self.pairs:
            if hmac.compare_digest(offered, known) and found is None:
                found = name
        return found


def token_file() -> Path:
    return Path(os.environ.get(TOKEN_FILE_ENV) or Path.home() / ".config" / "mrrctl" / "token")


def parse_tokens(text: str, where: str) -> tuple[tuple[str, bytes], ...]:
    pairs = []
    for k, line in enumerate(text.splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, _, secret = line.rpartition(":")
        name = name or "default"
        if len(secret) < 16 or not secret.isascii() or not secret.isprintable() or " " in secret:
            raise InputError(f"{where} line {k + 1}", "a token must be at least 16 printable ASCII characters "
                                                      "without spaces")
        if not set(name) <= _NAME_CHARS or len(name) > 64:
            raise InputError(f"{where} line {k + 1}", f"token name {name!r}: up to 64 of [A-Za-z0-9_.@-]")
        pairs.append((name, secret.encode()))
    return tuple(pairs)


def load_tokens() -> Tokens:
    """The server's tokens: the variable, else the file if it exists (refused if others can read it)."""
    if os.environ.get(TOKEN_ENV):
        return Tokens(parse_tokens(os.environ[TOKEN_ENV], TOKEN_ENV), f"${TOKEN_ENV}")
    path = token_file()
    try:
        mode = path.stat().st_mode
        text = path.read_text()
    except FileNotFoundError:
        return Tokens((), "")
    except OSError as e:
        raise InputError(str(path), f"cannot read the token file: {e.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise InputError(str(path), f"the token file is accessible to other users (mode {stat.filemode(mode)}); "
                                    f"chmod 600 {path}")
    pairs = parse_tokens(text, str(path))
    if not pairs:
        raise InputError(str(path), "the token file holds no token")
    return Tokens(pairs, str(path))


def client_token() -> str | None:
    """The secret a CLI sends: the first token of the variable or the file; None if there is none."""
    tokens = load_tokens()
    return tokens.pairs[0][1].decode() if tokens.pairs else None


def auth_headers() -> dict[str, str]:
    secret = client_token()
    return {} if secret is None else {"Authorization": f"Bearer {secret}"}


def ensure_token_file() -> tuple[Path, bool]:
    """The token file, created (mode 0600, a fresh secrets.token_urlsafe) if missing: (path, created)."""
    path = token_file()
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return path, False
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_urlsafe(32) + "\n")
    return path, True


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_binding(host: str, tokens: Tokens) -> None:
    """Beyond the loopback every mutation must be authenticated: refuse to serve without a token."""
    if not tokens.pairs and not is_loopback(host):
        raise InputError("--host", f"binding to {host!r} (beyond the loopback) requires a token: set {TOKEN_ENV} "
                                   f"or create {token_file()} (mode 0600), e.g. by running `mrrctl up` once")


_bearer = HTTPBearer(auto_error=False, description="the config_api token (MRRCTL_TOKEN or ~/.config/mrrctl/token)")


def unauthorized(reason: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, {"where": "Authorization", "reason": reason},
                         headers={"WWW-Authenticate": "Bearer"})


def requester(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> str:
    """Who makes a change: the name of the presented token; ``local`` if the server has none."""
    tokens: Tokens = request.app.state.tokens
    if not tokens.pairs:
        return LOCAL
    if credentials is None:
        raise unauthorized("this endpoint changes state: send 'Authorization: Bearer <token>' (the token of "
                           f"{TOKEN_ENV} or ~/.config/mrrctl/token)")
    name = tokens.name_of(credentials.credentials)
    if name is None:
        raise unauthorized("the bearer token is not valid")
    return name
