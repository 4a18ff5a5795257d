"""Secrets kept out of messages: a URL's password masked, and the values of the secret storage options
(those whose names ``site.is_secret_option`` matches) found so that error texts can mask them."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from bimlabel_core.config.site import is_secret_option


def redact_url(url: str) -> str:
    """The URL without a password in its user part (``smb://user:***@host/...``)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))


def secret_values(options: Mapping[str, Any], inside_secret: bool = False) -> list[str]:
    """The values of the secret options, at any depth (to be masked in messages)."""
    found = []
    for name, value in options.items():
        secret = inside_secret or is_secret_option(str(name))
        if isinstance(value, Mapping):
            found += secret_values(value, secret)
        elif secret and isinstance(value, str | bytes) and value:
            found.append(value.decode(errors="replace") if isinstance(value, bytes) else value)
    return found


def masked_one_line(exc: BaseException, secrets: Iterable[str]) -> str:
    """``<type>: <first line of the message>`` (at most 300 characters), each of `secrets` as ``***``."""
    lines = str(exc).strip().splitlines()
    text = f"{type(exc).__name__}: {lines[0]}"[:300] if lines else type(exc).__name__
    for secret in secrets:
        text = text.replace(secret, "***")
    return text
