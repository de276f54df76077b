"""Where the client finds its server and token: explicit arguments, then ``NBVH_SERVER`` / ``NBVH_TOKEN`` /
``NBVH_PROFILE``, then the config file (``$NBVH_CONFIG``, else ``$XDG_CONFIG_HOME/nbvh/config.toml``, else
``~/.config/nbvh/config.toml``), whose tables are profiles:

    [default]
    server = "render-farm:50051"
    token = "nbvh_..."

    [staging]
    server = "grpcs://nbvh.staging.example:443"
    token_file = "~/.secrets/nbvh-staging"
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # the same parser, before it joined the standard library
    import tomli as tomllib

DEFAULT_SERVER = "localhost:50051"


@dataclass(frozen=True)
class ClientSettings:
    server: str = DEFAULT_SERVER
    """"host:port" (plaintext), "grpc://host:port" (plaintext) or "grpcs://host:port" (TLS)."""
    token: str = ""
    """Bearer API token (empty: none, for a server on loopback without tokens)."""
    ca_file: str = ""
    """PEM file of the certificate authority that signed the server's certificate (TLS; default: system roots)."""

    @property
    def target(self) -> str:
        for scheme in ("grpcs://", "grpc://"):
            if self.server.startswith(scheme):
                return self.server[len(scheme) :].rstrip("/")
        return self.server

    @property
    def tls(self) -> bool:
        return self.server.startswith("grpcs://") or bool(self.ca_file)

    @classmethod
    def resolve(
        cls, server: str | None = None, token: str | None = None, profile: str | None = None, ca_file: str | None = None
    ) -> ClientSettings:
        file_values = _profile(profile or os.environ.get("NBVH_PROFILE") or "default")
        token_file = file_values.get("token_file")
        file_token = Path(token_file).expanduser().read_text().strip() if token_file else file_values.get("token", "")
        return cls(
            server=server or os.environ.get("NBVH_SERVER") or file_values.get("server") or DEFAULT_SERVER,
            token=token or os.environ.get("NBVH_TOKEN") or file_token or "",
            ca_file=ca_file or os.environ.get("NBVH_CA_FILE") or file_values.get("ca_file", ""),
        )


def config_path() -> Path:
    if os.environ.get("NBVH_CONFIG"):
        return Path(os.environ["NBVH_CONFIG"]).expanduser()
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "nbvh" / "config.toml"


def _profile(name: str) -> dict[str, str]:
    path = config_path()
    if not path.is_file():
        return {}
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ValueError(f"{path}: [{name}] must be a table")
    return {k: str(v) for k, v in table.items()}
