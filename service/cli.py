"""``scatterdet serve``: the detection service on a local bundle (uvicorn).

    scatterdet serve --bundle models/scatterdet-synth --port 8000
    python -m service.cli --bundle models/scatterdet-synth     # the same, standalone

The bundle is loaded and verified once at start-up (``load_bundle``: manifest, checksums,
config hash); a bad bundle stops the command with its error before anything listens. Binds
127.0.0.1 unless told otherwise. Every :class:`~service.limits.ServiceSettings` field is a
flag (``--max-body-bytes``, ``--max-concurrency``, ``--queue``, ``--timeout``, ...), and
``--detector2d`` / ``--detector2d-classes`` / ``--detector2d-threshold`` choose what finds 2D
boxes in requests without them (``sdk.detector2d_choice``). ``--api-key-file`` (or
``SCATTERDET_API_KEY``) sets the API keys (:mod:`service.auth`), ``--ssl-certfile`` and
``--ssl-keyfile`` serve HTTPS; binding beyond loopback without a key, or with a key but
without TLS, prints a warning. Imports only argparse (and those flags' light module) until
run.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from typing import Any

from sdk.detector2d_choice import add_detector2d_arguments

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _settings_fields() -> list[tuple[str, Any]]:
    from service.limits import ServiceSettings

    return [(f.name, f.default) for f in dataclasses.fields(ServiceSettings)]


def _bool(text: str) -> bool:
    v = text.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from service.limits import SETTING_HELP

    p.add_argument("--bundle", help="bundle directory (default: the shipped "
                                    "models/scatterdet-synth)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--workers", type=int, default=1,
                   help="server processes, each with its own detector (default 1)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads per session")
    p.add_argument("--providers", nargs="+", help="onnxruntime providers (cpu, cuda, ...)")
    p.add_argument("--log-level", default="info",
                   choices=("critical", "error", "warning", "info", "debug"))
    p.add_argument("--no-access-log", action="store_true", help="no per-request log lines")
    p.add_argument("--api-key-file", metavar="PATH",
                   help="API keys, one per line (blank lines and # comments ignored): every "
                        "request but /healthz, /readyz and the /viewer page then needs "
                        "'Authorization: Bearer <key>'. Or set SCATTERDET_API_KEY "
                        "(comma-separated keys)")
    p.add_argument("--ssl-certfile", metavar="PEM",
                   help="serve HTTPS with this certificate chain (and --ssl-keyfile)")
    p.add_argument("--ssl-keyfile", metavar="PEM", help="the private key of --ssl-certfile")
    add_detector2d_arguments(p.add_argument_group("2D detector (requests without 2D boxes)"))
    group = p.add_argument_group("limits and scheduling (docs/SERVICE.md)")
    for name, default in _settings_fields():
        kind: Any = _bool if isinstance(default, bool) else type(default)
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, type=kind,
                           default=default,
                           help=f"{SETTING_HELP.get(name, name)} (default {default})")


def exposure_warnings(host: str, keyed: bool, tls: bool) -> list[str]:
    """What to warn of before binding ``host`` with (``keyed``) or without API keys, with or
    without TLS: beyond loopback, no key lets anyone in, and a key without TLS crosses the
    network readable."""
    if host in LOOPBACK:
        return []
    if not keyed:
        return [f"binding {host} without an API key: anyone who can reach this port can run "
                "detections and read /v1/model and /metrics (give --api-key-file or "
                "SCATTERDET_API_KEY; docs/SERVICE.md)"]
    if not tls:
        return [f"binding {host} without TLS: the API key crosses the network readable "
                "(terminate TLS in front of the service, or give --ssl-certfile and "
                "--ssl-keyfile; docs/SERVICE.md)"]
    return []


def tls_options(certfile: str | None, keyfile: str | None) -> dict[str, str]:
    """uvicorn's ``ssl_certfile`` / ``ssl_keyfile`` of the flags: both or neither."""
    if (certfile is None) != (keyfile is None):
        raise ValueError("--ssl-certfile and --ssl-keyfile go together (HTTPS needs both)")
    if certfile is None or keyfile is None:
        return {}
    return {"ssl_certfile": certfile, "ssl_keyfile": keyfile}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="HTTP detection service (POST /detect) on a local bundle")
    add_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import json
    import os
    from pathlib import Path

    import uvicorn

    from runtime.bundle import load_bundle
    from sdk.detector import default_bundle_path
    from sdk.detector2d_choice import choice_of_args
    from service.app import ENV_CONFIG, create_app
    from service.auth import load_api_keys
    from service.inference import serving_detector
    from service.limits import ServiceSettings

    settings = ServiceSettings(**{name: getattr(args, name) for name, _ in _settings_fields()})
    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    choice = choice_of_args(args)
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    keys = load_api_keys(args.api_key_file)  # a bad key file stops here, before the bundle
    tls = tls_options(args.ssl_certfile, args.ssl_keyfile)
    if keys is not None:
        print(f"scatterdet serve: {keys.describe()}", file=sys.stderr)
    for warning in exposure_warnings(args.host, keys is not None, bool(tls)):
        print(f"scatterdet serve: warning: {warning}", file=sys.stderr)
    common: dict[str, Any] = {"host": args.host, "port": args.port,
                              "log_level": args.log_level, "access_log": not args.no_access_log,
                              "server_header": False, **tls}
    if args.workers == 1:
        detector = serving_detector(bundle, providers=args.providers, threads=args.threads,
                                    detector2d=choice)
        uvicorn.run(create_app(detector, settings, api_keys=keys), **common)
        return 0
    load_bundle(bundle)  # verify once here, for a clear error before the workers start
    choice.check()  # and the user's 2D detector
    os.environ[ENV_CONFIG] = json.dumps({"bundle": str(bundle.resolve()),
                                         "threads": args.threads,
                                         "providers": args.providers,
                                         "settings": settings.to_dict(),
                                         "detector2d": choice.to_dict(),
                                         # the workers read the keys themselves: never in
                                         # the environment's config
                                         "api_key_file": None if args.api_key_file is None
                                         else str(Path(args.api_key_file).resolve())})
    uvicorn.run("service.app:create_app_from_env", factory=True, workers=args.workers,
                **common)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``scatterdet serve`` without the rest of the CLI (``python -m service.cli``)."""
    parser = argparse.ArgumentParser(prog="scatterdet serve",
                                     description="HTTP detection service on a local bundle.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:  # bundle errors, bad settings: the message says which
        print(f"scatterdet serve: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
