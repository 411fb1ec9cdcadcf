"""Authenticated swarms: Zenoh user/password authentication for every peer.

Zenoh 1.x checks credentials while it opens each transport (the unicast
handshake), before any declaration or sample is exchanged. When a peer has
``transport/auth/usrpwd`` configured:

- as the *accepting* side it refuses every incoming link that brings no
  credentials (``UsrPwd extension - Recv InitSyn. Expected extension.``), an
  unknown user (``... Invalid user.``) or a wrong password
  (``... Invalid password.``); these appear in Zenoh's log at debug level,
  while the refused peer logs ``Received a close message ... in response to an
  InitSyn`` (no credentials) or ``... an OpenSyn`` (wrong ones) at error level;
- as the *connecting* side it gives up on a listener that does not run the
  authentication, so an authenticated peer never joins an open one.

A refused peer gets no session at all: it receives nothing, what it publishes
reaches nobody, and it learns no locators through gossip. In peer mode every
pair of peers authenticates in both roles, so each peer needs its own
``user``/``password`` *and* a ``dictionary_file`` that lists every user of the
swarm, one ``user:password`` a line. The simplest deployment copies one
dictionary file to every machine.

The handshake is an HMAC challenge-response, so the password never crosses
the wire, but the traffic afterwards is not encrypted: use ``tls/`` endpoints
as well where the network is not trusted.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover - typing only
    import zenoh

#: The user/password keys of a run file's authentication section.
PASSWORD_KEYS: tuple[str, ...] = ("user", "password", "dictionary_file")
#: Every key of the section: ``roles = true`` is a certificate per process (:mod:`agent.roles`).
ACCEPTED_KEYS: tuple[str, ...] = (*PASSWORD_KEYS, "roles")

#: The Zenoh configuration keys :func:`apply_credentials` sets.
ZENOH_KEYS: dict[str, str] = {
    "user": "transport/auth/usrpwd/user",
    "password": "transport/auth/usrpwd/password",
    "dictionary_file": "transport/auth/usrpwd/dictionary_file",
}


@dataclass(frozen=True)
class Credentials:
    """What one peer presents to the swarm, and whom it accepts.

    Parameters
    ----------
    user : str
        This peer's user name; it must be listed in the dictionary of every
        peer it connects to or accepts.
    password : str
        This peer's password (hidden from ``repr``).
    dictionary_file : Path
        Absolute path of the ``user:password`` file of every user this peer
        accepts.
    """

    user: str
    password: str = field(repr=False)
    dictionary_file: Path

    def __post_init__(self) -> None:
        _check_user(self.user, "user")
        _check_password(self.password, f"password of {self.user!r}")


def _check_user(user: object, what: str) -> str:
    if not isinstance(user, str) or not user:
        raise ConfigError(f"{what} must be a non-empty string, got {user!r}")
    if ":" in user or user != user.strip() or any(c in user for c in "\r\n"):
        raise ConfigError(
            f"{what} {user!r} must not contain ':', line breaks or surrounding spaces"
        )
    return user


def _check_password(password: object, what: str) -> str:
    if not isinstance(password, str) or not password:
        raise ConfigError(f"{what} must be a non-empty string")
    if password != password.strip() or any(c in password for c in "\r\n"):
        # Zenoh trims dictionary entries, so such a password could never match
        raise ConfigError(f"{what} must not contain line breaks or surrounding spaces")
    return password


def read_dictionary(path: Path | str) -> dict[str, str]:
    """Parse a Zenoh user/password dictionary file as Zenoh does.

    Parameters
    ----------
    path : Path or str
        A text file with one ``user:password`` entry a line; blank lines are
        skipped, the first ``:`` separates user from password, and both are
        stripped of surrounding spaces.

    Returns
    -------
    dict of str to str
        User name to password.

    Raises
    ------
    ConfigError
        The file is missing or unreadable, or a line is not ``user:password``
        with a non-empty user and password.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"dictionary file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"dictionary file {path} cannot be read: {error}") from None
    users: dict[str, str] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        user, password = user.strip(), password.strip()
        if not sep or not user or not password:
            raise ConfigError(
                f"dictionary file {path}, line {number}: expected 'user:password' "
                "with a non-empty user and password"
            )
        users[user] = password
    if not users:
        raise ConfigError(f"dictionary file {path} lists no 'user:password' entry")
    return users


def write_dictionary(path: Path | str, users: dict[str, str]) -> Path:
    """Write a Zenoh user/password dictionary file, readable by its owner only.

    Parameters
    ----------
    path : Path or str
        Where to write; an existing file is replaced.
    users : dict of str to str
        User name to password, at least one entry. User names must not contain
        ``:``; neither may contain line breaks or surrounding spaces.

    Returns
    -------
    Path
        ``path``, for chaining.

    Raises
    ------
    ConfigError
        ``users`` is empty or holds an invalid name or password.
    """
    if not users:
        raise ConfigError("a dictionary file needs at least one user")
    lines = []
    for user, password in users.items():
        _check_user(user, "dictionary user")
        _check_password(password, f"password of dictionary user {user!r}")
        lines.append(f"{user}:{password}\n")
    path = Path(path)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
        handle.writelines(lines)
    os.chmod(path, 0o600)  # also when the file existed with wider permissions
    return path


def credentials_from_section(
    section: Mapping[str, Any] | None, base_dir: Path | str | None = None
) -> Credentials | None:
    """Validate a run file's authentication section.

    Parameters
    ----------
    section : dict or None
        ``{"user": ..., "password": ..., "dictionary_file": ...}``; ``None``
        or an empty dict means "no authentication".
    base_dir : Path or str, optional
        Directory a relative ``dictionary_file`` is resolved against (for
        example the run file's directory); the current directory if omitted.

    Returns
    -------
    Credentials or None
        ``None`` when the section is absent or empty.

    Raises
    ------
    ConfigError
        Unknown keys (the message names the accepted ones), a missing or
        non-string value, a missing or malformed dictionary file, or a
        ``user``/``password`` that the dictionary does not list: peers sharing
        that dictionary would refuse this peer.
    """
    if section is None:
        return None
    if not isinstance(section, dict):
        raise ConfigError(f"the authentication section must be a table, got {section!r}")
    if not section:
        return None
    unknown = sorted(set(section) - set(ACCEPTED_KEYS))
    if unknown:
        raise ConfigError(
            f"unknown authentication key(s) {', '.join(map(str, unknown))}; "
            f"accepted: {', '.join(ACCEPTED_KEYS)}"
        )
    roles_on(section)
    if not set(section) & set(PASSWORD_KEYS):
        return None  # roles alone: certificates, no user/password
    missing = [key for key in PASSWORD_KEYS if key not in section]
    if missing:
        raise ConfigError(
            f"user/password authentication needs {', '.join(PASSWORD_KEYS)}; missing: "
            f"{', '.join(missing)}"
        )
    user = _check_user(section["user"], "authentication user")
    password = _check_password(section["password"], "authentication password")
    raw_path = section["dictionary_file"]
    if not isinstance(raw_path, str | os.PathLike) or not str(raw_path):
        raise ConfigError(f"dictionary_file must be a path string, got {raw_path!r}")
    path = Path(raw_path).expanduser()
    if not path.is_absolute():
        path = Path(base_dir if base_dir is not None else Path.cwd()) / path
    path = path.resolve()
    if not path.is_file():
        raise ConfigError(f"dictionary file {path} does not exist")
    users = read_dictionary(path)
    if users.get(user) != password:
        problem = "does not list" if user not in users else "has another password for"
        raise ConfigError(
            f"dictionary file {path} {problem} user {user!r}; peers that share it "
            "would refuse this one"
        )
    return Credentials(user=user, password=password, dictionary_file=path)


def roles_on(section: Mapping[str, object] | None) -> bool:
    """``[auth] roles``: a certificate per process and Zenoh access control (off by default).

    Raises
    ------
    ConfigError
        ``roles`` is not a boolean.
    """
    value = (section or {}).get("roles", False)
    if not isinstance(value, bool):
        raise ConfigError(f"auth.roles must be true or false, got {value!r}")
    return value


def apply_credentials(config: zenoh.Config, credentials: Credentials | None) -> None:
    """Turn on user/password authentication in a Zenoh configuration.

    Sets ``transport/auth/usrpwd/user``, ``transport/auth/usrpwd/password``
    and ``transport/auth/usrpwd/dictionary_file``. Does nothing when
    ``credentials`` is ``None``.

    Parameters
    ----------
    config : zenoh.Config
        Modified in place; apply before ``zenoh.open``.
    credentials : Credentials or None
        From :func:`credentials_from_section`.

    Raises
    ------
    ConfigError
        Zenoh refuses a value.
    """
    if credentials is None:
        return
    values = {
        "user": credentials.user,
        "password": credentials.password,
        "dictionary_file": str(credentials.dictionary_file),
    }
    for name, key in ZENOH_KEYS.items():
        try:
            config.insert_json5(key, json.dumps(values[name]))
        except Exception as error:  # zenoh raises its own ZError
            raise ConfigError(f"Zenoh refused {key}: {error}") from None
