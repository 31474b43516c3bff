"""Optional API keys: REST `Authorization: Bearer K` or `X-API-Key: K`, gRPC `authorization` metadata.

No keys configured means auth is off. Keys are compared with `hmac.compare_digest` against
every configured key (no early exit on the first match), so timing reveals nothing about
which key, or how much of one, matched.
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable
from pathlib import Path

__all__ = ["ApiKeys", "load_keys"]


def load_keys(env_value: str = "", key_file: Path | None = None) -> list[str]:
    keys = [k.strip() for k in env_value.split(",") if k.strip()]
    if key_file is not None:
        for line in key_file.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                keys.append(line)
    return keys


class ApiKeys:
    def __init__(self, keys: Iterable[str]):
        self._keys = [k.encode() for k in keys]

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def valid(self, candidate: str | None) -> bool:
        if not self._keys:
            return True
        if not candidate:
            return False
        given = candidate.encode()
        ok = False
        for key in self._keys:
            ok |= hmac.compare_digest(given, key)
        return ok

    def valid_all(self, candidates: list[str]) -> bool:
        """At least one key, and every one valid: a request that also carries a wrong key is refused.

        Taking whichever header happened to hold a right key would let a client (or a proxy in front
        of it) send a wrong credential and be served anyway, which is what the OpenAPI document's
        alternative schemes promise against.
        """
        if not self._keys:
            return True
        return bool(candidates) and all([self.valid(c) for c in candidates])  # a list: no early exit

    @staticmethod
    def from_headers(authorization: str | None, x_api_key: str | None) -> list[str]:
        """The keys a request carries: `X-API-Key`, and the token of `Authorization: Bearer`.

        A present but empty or non-bearer value counts as a wrong key (an empty string), not as none.
        """
        keys = []
        if x_api_key is not None:
            keys.append(x_api_key.strip())
        if authorization is not None:
            scheme, _, token = authorization.strip().partition(" ")
            keys.append(token.strip() if scheme.lower() == "bearer" else "")
        return keys
