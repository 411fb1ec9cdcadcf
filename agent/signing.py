"""Signed flooding items: every agent signs its own items, every receiver checks them.

Zenoh's access control ties a key to its publisher, but a flooding item travels
on whichever edge relays it (:mod:`agent.flooding`), so the key cannot say who
made it. With roles on (:mod:`agent.roles`) each item carries an Ed25519
signature by its origin over

    context || item

where ``context`` is the run's key prefix and a zero byte (an item of one run
cannot be replayed in another) and ``item`` the packed item without its
signature. A receiver drops every item whose signature does not verify under
its origin's public key, and counts the message (reason ``signature``). An
item carries no variance, so even a valid one weighs what one measurement of
its origin weighs, no more.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519

from agent.arrays import BoolArray, RecordArray
from agent.errors import ConfigError
from agent.flooding import SIGNATURE_BYTES
from agent.roles import PUBLIC_KEYS_FILE, agent_role


def _context(prefix: str) -> bytes:
    return prefix.encode("utf-8") + b"\0"


def _rows(items: RecordArray) -> list[bytes]:
    """Each item's packed bytes, its signature last (:data:`SIGNATURE_BYTES`)."""
    raw = np.ascontiguousarray(items).view(np.uint8).reshape(len(items), items.dtype.itemsize)
    return [bytes(row) for row in raw]


class ItemSigner:
    """One agent's signing key: signs the items it makes.

    Parameters
    ----------
    key : Ed25519PrivateKey
    prefix : str
        The run's key prefix (part of what is signed).
    """

    def __init__(self, key: ed25519.Ed25519PrivateKey, prefix: str) -> None:
        self._key = key
        self._context = _context(prefix)

    def sign(self, items: RecordArray) -> RecordArray:
        """``items`` (a signed dtype) with their ``signature`` field filled in."""
        signed = items.copy()
        for index, row in enumerate(_rows(items)):
            body = row[:-SIGNATURE_BYTES]
            signed["signature"][index] = np.frombuffer(self._key.sign(self._context + body),
                                                       dtype=np.uint8)
        return signed


class ItemVerifier:
    """Every agent's public key: checks the signature of each item against its origin.

    An item verified once is not verified again when it is relayed once more.
    """

    def __init__(self, public_keys: list[ed25519.Ed25519PublicKey], prefix: str) -> None:
        self._keys = public_keys
        self._context = _context(prefix)
        self._verified: set[bytes] = set()

    def valid(self, items: RecordArray) -> BoolArray:
        """Which of ``items`` carry a valid signature of their origin (bool, one each)."""
        ok = np.zeros(len(items), dtype=bool)
        for index, whole in enumerate(_rows(items)):
            if whole in self._verified:  # a copy relayed again: checked once is enough
                ok[index] = True
                continue
            origin = int(items["origin"][index])
            if not 0 <= origin < len(self._keys):
                continue
            body, signature = whole[:-SIGNATURE_BYTES], whole[-SIGNATURE_BYTES:]
            try:
                self._keys[origin].verify(signature, self._context + body)
            except InvalidSignature:
                continue
            self._verified.add(whole)
            ok[index] = True
        return ok


def load_signer(directory: Path, agent: int, prefix: str) -> ItemSigner:
    """Agent ``agent``'s signer from ``directory/agent-<k>.signing.key``.

    Raises
    ------
    ConfigError
        The key file is missing or holds no Ed25519 private key.
    """
    path = directory / f"{agent_role(agent)}.signing.key"
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as error:
        raise ConfigError(f"signing key {path} cannot be read: {error} (flowswarm "
                          "credentials writes one per agent, beside its .json5)") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ConfigError(f"signing key {path} is not an Ed25519 private key")
    return ItemSigner(key, prefix)


def load_verifier(directory: Path, agents: int, prefix: str) -> ItemVerifier:
    """Every agent's public key from ``directory/signing-keys.json``.

    Raises
    ------
    ConfigError
        The file is missing, malformed, or lacks one of the ``agents`` agents.
    """
    path = directory / PUBLIC_KEYS_FILE
    try:
        table = json.loads(path.read_text(encoding="utf-8"))
        keys = [ed25519.Ed25519PublicKey.from_public_bytes(bytes.fromhex(table[agent_role(k)]))
                for k in range(agents)]
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist (flowswarm credentials writes it beside "
                          "the role files)") from None
    except KeyError as error:
        raise ConfigError(f"{path} has no public key of {error.args[0]} (made for fewer "
                          "agents than this run has?)") from None
    except (OSError, ValueError, TypeError, AttributeError) as error:
        raise ConfigError(f"{path} cannot be read: {error}") from None
    return ItemVerifier(keys, prefix)


__all__ = ["SIGNATURE_BYTES", "ItemSigner", "ItemVerifier", "load_signer", "load_verifier"]
