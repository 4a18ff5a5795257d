"""Storage options: the fsspec options of a location, from the site's ``[storage.<protocol>]`` table with
its secrets read from the environment, and each table checked against what its protocol's filesystem
takes."""

from __future__ import annotations

import difflib
import inspect
import os
from collections.abc import Callable, Mapping
from typing import Any

from bimlabel_core.config.site import ENV_SUFFIX, Site, StorageConfig, protocol_of
from bimlabel_core.storage.redaction import redact_url


def storage_options_for(url: str, site: Site, environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """fsspec options for a location of `site`: its ``[storage.<protocol>]`` table, secrets read now.

    ``<option>_env = "VAR"`` becomes ``<option> = environ["VAR"]`` at the same depth (so
    ``client_kwargs = {aws_secret_access_key_env = "AWS_SECRET"}`` works); ValueError naming the
    variable when it is unset or empty, and for an option the protocol does not take
    (:func:`check_storage_options`). Locations whose protocol has no table get ``{}``.
    """
    protocol = protocol_of(url)
    config = site.storage.get(protocol)
    if config is None:
        return {}
    _check_storage_table(site, config)
    environ = os.environ if environ is None else environ
    options = _plain(config.options)
    for dotted, variable in config.secret_env.items():
        value = environ.get(variable)
        if not value:
            raise ValueError(f"{site.path}: storage.{protocol}.{dotted}{ENV_SUFFIX}: environment variable "
                             f"{variable} is not set (needed for {redact_url(url)})")
        *parents, name = dotted.split(".")
        table = options
        for parent in parents:
            table = table.setdefault(parent, {})
        table[name] = value
    return options


def _plain(options: Mapping[str, Any]) -> dict[str, Any]:
    """A nested copy with plain dicts (the site's tables are read-only mappings)."""
    return {k: _plain(v) if isinstance(v, Mapping) else v for k, v in options.items()}


def check_storage_options(site: Site) -> None:
    """ValueError (one line, naming the site file, the key and the option) for an option of a
    ``[storage.<protocol>]`` table that the protocol's fsspec filesystem does not take, or for a
    protocol whose package is missing. Only each table's top-level names are checked (the contents of
    ``client_kwargs`` and the like belong to the library they are passed to)."""
    for config in site.storage.values():
        _check_storage_table(site, config)


def _check_storage_table(site: Site, config: StorageConfig) -> None:
    key = f"storage.{config.protocol}"
    try:
        accepted = accepted_storage_options(config.protocol)
    except ImportError:
        raise ValueError(f"{site.path}: {key}: {missing_package_message(config.protocol)}") from None
    written = [(name, name) for name in config.options]
    written += [(dotted + ENV_SUFFIX, dotted) for dotted in config.secret_env if "." not in dotted]
    for name, option in sorted(written):
        if option in accepted:
            continue
        if not accepted:
            raise ValueError(f"{site.path}: {key}.{name}: {config.protocol}:// takes no storage options "
                             f"(remove {option!r})")
        close = difflib.get_close_matches(option, sorted(accepted), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(f"{site.path}: {key}.{name}: {option!r} is not an option of {config.protocol}:// "
                         f"({hint}it takes {', '.join(sorted(accepted))})")


_SET_BY_BIMLABEL = frozenset({"skip_instance_cache", "asynchronous", "loop"})
"""Filesystem arguments that a site file may not set: fetching passes them itself, or they make no
sense outside Python (an event loop)."""


def accepted_storage_options(protocol: str) -> frozenset[str]:
    """The option names the fsspec filesystem of `protocol` takes (empty for 'file': a local path
    needs none): its __init__'s named and documented parameters; for 'sftp' also those of
    paramiko.SSHClient.connect, which fsspec passes its other options to. ImportError when the
    protocol's package is missing."""
    if protocol == "file":
        return frozenset()
    import fsspec

    cls = fsspec.get_filesystem_class(protocol)
    names = _parameter_names(cls.__init__) | _documented_names(cls.__doc__) | _documented_names(
        cls.__init__.__doc__)
    if protocol == "sftp":
        import paramiko

        names |= _parameter_names(paramiko.SSHClient.connect) - {"hostname"}  # the URL's host
    return frozenset(names - _SET_BY_BIMLABEL - _var_names(cls.__init__))


def _parameter_names(function: Callable[..., Any]) -> set[str]:
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {p.name for p in inspect.signature(function).parameters.values() if p.kind in kinds} - {"self"}


def _var_names(function: Callable[..., Any]) -> set[str]:
    kinds = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return {p.name for p in inspect.signature(function).parameters.values() if p.kind in kinds}


def _documented_names(doc: str | None) -> set[str]:
    """Names in a numpydoc ``Parameters`` section (``name : type`` or ``name: type`` lines), e.g. the
    ``temppath`` and ``host_key_policy`` that fsspec's SFTP filesystem takes from its **ssh_kwargs."""
    lines = inspect.cleandoc(doc or "").splitlines()
    names: set[str] = set()
    inside = False
    for i, line in enumerate(lines):
        heading = i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"} and line.strip()
        if heading:
            inside = line.strip() == "Parameters"
        elif inside and line[:1].isalpha():
            name = line.split(":", 1)[0].strip()
            if ":" in line and name.isidentifier():
                names.add(name)
    return names


def missing_package_message(protocol: str) -> str:
    """What to install to read `protocol`:// (the end of an error line)."""
    hints = {"s3": "pip install 'bimlabel[s3]'", "sftp": "pip install 'bimlabel[sftp]'",
             "smb": "pip install smbprotocol"}
    return (f"reading {protocol}:// needs a package that is missing "
            f"({hints.get(protocol, 'install its fsspec backend')})")
