"""``vprloc keys create|list|revoke``: API keys, on the database directly or through a server's admin
routes (``--http`` with an admin key).

A key is shown once, when it is made (on the last line, for scripts); afterwards only its prefix.
"""
from __future__ import annotations

import json
import sys

from .failures import CLIError
from .output import table, when
from .parsing import enum_values
from .remote import api_client
from .settings import CLIENT_TLS, STORE, flags, settings_from
from .target import Here, over_http


def register(sub) -> None:
    keys = sub.add_parser("keys", help="API keys").add_subparsers(dest="keys_command", required=True)

    def keys_flags(p):
        flags(p, *STORE, "http", "api_key", *CLIENT_TLS, help={
            "http": "HTTP API base URL: act through the server's admin routes instead of the database",
            "api_key": "with --http: an admin API key"})

    kc = keys.add_parser("create", help="create a key; prints it once, on the last line")
    kc.add_argument("--scope", required=True, choices=enum_values("service.db.models", "Scope"), metavar="SCOPE",
                    help="metrics: read /metrics only (a Prometheus scrape key); robot: localize; operator: also "
                         "maps and jobs; admin: also keys and server-side dataset folders")
    kc.add_argument("--name", help="a label for the key")
    keys_flags(kc)
    kc.set_defaults(func=create)
    kl = keys.add_parser("list", help="list keys: prefix, scope, name, created, last used, revoked (never the key)")
    kl.add_argument("--json", action="store_true", help="print JSON instead of a table")
    keys_flags(kl)
    kl.set_defaults(func=list_keys)
    kr = keys.add_parser("revoke", help="revoke a key: its calls and open streams end within seconds")
    kr.add_argument("prefix", metavar="PREFIX", help="the key's prefix as `vprloc keys list` shows it (or the key)")
    keys_flags(kr)
    kr.set_defaults(func=revoke)


def _over_http(args, settings) -> bool:
    """Through the server's admin routes (which need an admin key), or on the database."""
    if not over_http(args, settings, directly="the database directly"):
        return False
    if not settings.api_key:
        raise CLIError("managing keys through the API needs an admin key: --key KEY (or VPRLOC_API_KEY)")
    return True


def create(args) -> int:
    from ..ops import keys as key_ops

    settings = settings_from(args)
    name = args.name or f"{args.scope} key"
    if _over_http(args, settings):
        with api_client(settings) as api:
            created = api.create_key(args.scope, name)
        plaintext, prefix = created["key"], created["prefix"]
    else:
        with Here(settings) as here:
            plaintext, key = key_ops.create(here.ops, args.scope, name)
        prefix = key.prefix
    print(f"created {args.scope} key {prefix}... (shown once; store it now)", file=sys.stderr)
    print(plaintext)
    return 0


def list_keys(args) -> int:
    from ..ops import keys as key_ops

    settings = settings_from(args)
    if _over_http(args, settings):
        with api_client(settings) as api:
            listed = api.list_keys()
    else:
        with Here(settings) as here:
            listed = [info.to_dict() for info in key_ops.list_keys(here.ops)]
    if args.json:
        print(json.dumps(listed, indent=1))
        return 0
    table(("PREFIX", "SCOPE", "NAME", "CREATED", "LAST USED", "REVOKED"),
          [(k["prefix"], k["scope"], k["name"], when(k["created_at"]), when(k["last_used_at"]), when(k["revoked_at"]))
           for k in listed])
    if not listed:
        print("(no keys)", file=sys.stderr)
    return 0


def revoke(args) -> int:
    from ..ops import keys as key_ops

    settings = settings_from(args)
    if _over_http(args, settings):
        with api_client(settings) as api:
            info = api.revoke_key(args.prefix)
    else:
        with Here(settings) as here:
            now, key = key_ops.revoke(here.ops, args.prefix)
        info = {**key.to_dict(), "revoked_now": now}
    if info["revoked_now"]:
        print(f"revoked {info['scope']} key {info['prefix']} ({info['name']}): its calls and open streams "
              f"end within the servers' key cache (VPRLOC_KEY_CACHE_S)")
    else:
        print(f"{info['scope']} key {info['prefix']} ({info['name']}) was already revoked at "
              f"{when(info['revoked_at'])}")
    return 0
