"""``scatterdet serve``: the detection service on a local bundle (uvicorn).

    scatterdet serve --bundle models/scatterdet-synth --port 8000
    python -m service.cli --bundle models/scatterdet-synth     # the same, standalone

The bundle is loaded and verified once at start-up (``load_bundle``: manifest, checksums,
config hash); a bad bundle stops the command with its error before anything listens. Binds
127.0.0.1 unless told otherwise. Every :class:`~service.limits.ServiceSettings` field is a
flag (``--max-body-bytes``, ``--max-concurrency``, ``--queue``, ``--timeout``, ...), and
``--detector2d`` / ``--detector2d-classes`` / ``--detector2d-threshold`` choose what finds 2D
boxes in requests without them (``sdk.detector2d_choice``). Imports only argparse (and those
flags' light module) until run.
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
    add_detector2d_arguments(p.add_argument_group("2D detector (requests without 2D boxes)"))
    group = p.add_argument_group("limits and scheduling (docs/SERVICE.md)")
    for name, default in _settings_fields():
        kind: Any = _bool if isinstance(default, bool) else type(default)
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, type=kind,
                           default=default,
                           help=f"{SETTING_HELP.get(name, name)} (default {default})")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="HTTP detection service (POST /detect) on a local bundle")
    add_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import json
    import logging
    import os
    from pathlib import Path

    import uvicorn

    from runtime.bundle import load_bundle
    from sdk.detector import default_bundle_path
    from sdk.detector2d_choice import choice_of_args
    from service.app import ENV_CONFIG, create_app
    from service.inference import serving_detector
    from service.limits import ServiceSettings

    settings = ServiceSettings(**{name: getattr(args, name) for name, _ in _settings_fields()})
    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    choice = choice_of_args(args)
    if args.host not in LOOPBACK:
        logging.getLogger("scatterdet.service").warning(
            "binding %s: the service is reachable beyond this machine", args.host)
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    common: dict[str, Any] = {"host": args.host, "port": args.port,
                              "log_level": args.log_level, "access_log": not args.no_access_log,
                              "server_header": False}
    if args.workers == 1:
        detector = serving_detector(bundle, providers=args.providers, threads=args.threads,
                                    detector2d=choice)
        uvicorn.run(create_app(detector, settings), **common)
        return 0
    load_bundle(bundle)  # verify once here, for a clear error before the workers start
    choice.check()  # and the user's 2D detector
    os.environ[ENV_CONFIG] = json.dumps({"bundle": str(bundle.resolve()),
                                         "threads": args.threads,
                                         "providers": args.providers,
                                         "settings": settings.to_dict(),
                                         "detector2d": choice.to_dict()})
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
