"""``relief keys``: generate the CURVE key pairs of a studio (server + one per client).

Writes the layout ``common.protocol.security`` reads (see there): ``DIR/server.key`` and
``DIR/server.key_secret``, and ``DIR/clients/NAME.key`` / ``NAME.key_secret`` per client,
with ``zmq.auth.create_certificates``. Secret files are made readable by their owner only.
Existing keys are never overwritten unless ``--force`` is given (a new server key means
every client needs the new ``server.key``). Point the scene at the folder with
``[server] security = "curve"`` and ``keys_dir = "DIR"``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import zmq
import zmq.auth

from common.cliargs import summary
from common.errors import ConfigError
from common.protocol.security import CLIENTS_DIR, SERVER_KEY_NAME, check_key_name


def _create(folder: Path, name: str, force: bool) -> Path:
    public = folder / f"{name}.key"
    secret = folder / f"{name}.key_secret"
    if not force and (public.exists() or secret.exists()):
        raise ConfigError("key already exists (pass --force to replace it)", file=str(public))
    folder.mkdir(parents=True, exist_ok=True)
    # generate in a private temporary folder, then move into place
    with tempfile.TemporaryDirectory(dir=folder, prefix=".keys-") as tmp:
        pub_tmp, sec_tmp = zmq.auth.create_certificates(tmp, name)
        os.chmod(sec_tmp, 0o600)
        os.replace(sec_tmp, secret)
        os.replace(pub_tmp, public)
    return public


def generate_keys(out: Path, clients: Sequence[str], *, force: bool = False) -> dict[str, Path]:
    """Key pairs for the server and each client in ``clients``; name -> public key file."""
    names = [check_key_name(c) for c in clients]
    if not names:
        raise ConfigError("give at least one client name", key="--clients",
                          hint="e.g. --clients front,right,back,left")
    if len(set(names)) != len(names) or SERVER_KEY_NAME in names:
        raise ConfigError(f"client names must be distinct and not '{SERVER_KEY_NAME}', got "
                          f"{', '.join(names)}", key="--clients")
    out.mkdir(parents=True, exist_ok=True)
    made = {SERVER_KEY_NAME: _create(out, SERVER_KEY_NAME, force)}
    for name in names:
        made[name] = _create(out / CLIENTS_DIR, name, force)
    return made


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief keys", description=summary(__doc__))
    parser.add_argument("--out", required=True, help="folder for the keys (the scene's keys_dir)")
    parser.add_argument("--clients", required=True,
                        help="comma-separated client key names, one per pair: front,right,...")
    parser.add_argument("--force", action="store_true", help="replace existing keys")
    args = parser.parse_args(list(argv))
    if not zmq.has("curve"):
        raise ConfigError("this libzmq has no CURVE support", hint="install a libzmq with "
                          "libsodium / tweetnacl (the pyzmq wheels have it)")
    clients = [c.strip() for c in args.clients.split(",") if c.strip()]
    made = generate_keys(Path(args.out), clients, force=args.force)
    for name, path in made.items():
        print(f"{name}: {path}")
    print(f"server host: {Path(args.out) / 'server.key_secret'} + {CLIENTS_DIR}/*.key; "
          f"client NAME: server.key + {CLIENTS_DIR}/NAME.key_secret")
    return 0
