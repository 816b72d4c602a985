"""`hrftc-gen`: the command line. Each sub-command is a thin layer over one pipeline stage."""

from __future__ import annotations

import argparse
import json
import sys

from . import __version__
from .errors import HrftcError


def _generate(args: argparse.Namespace) -> int:
    from .codegen import generate
    from .config import load_config

    config = load_config(args.config)
    out = generate(config, args.out)
    print(f"wrote {out}/ (config {config.sha256()[:12]})")
    return 0


def _verify(args: argparse.Namespace) -> int:
    from .verify import format_report, verify_folder

    report = verify_folder(args.out, samples=args.samples, seed=args.seed)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(format_report(report))
    return 0 if report.passed else 1


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(
        prog="hrftc-gen",
        description="Hybrid robust fault-tolerant control of the A465 arm: CasADi model to"
                    " verified C99.")
    top.add_argument("--version", action="version", version=f"hrftc-gen {__version__}")
    commands = top.add_subparsers(dest="command", required=True, metavar="COMMAND")

    gen = commands.add_parser("generate", help="emit the C sources (default into generated/)")
    gen.add_argument("--config", metavar="FILE", help="TOML file overriding the defaults")
    gen.add_argument("--out", metavar="DIR", default="generated", help="output folder")
    gen.set_defaults(run=_generate)

    ver = commands.add_parser("verify", help="compile the C and compare it with the symbolic"
                                             " model; exit 1 on any mismatch")
    ver.add_argument("--out", metavar="DIR", default="generated", help="folder to verify")
    ver.add_argument("--samples", metavar="N", type=_positive_int, default=1000,
                     help="random points per function (plus a 10 s trajectory); default 1000")
    ver.add_argument("--seed", type=int, default=0, help="seed of the random points")
    ver.add_argument("--json", action="store_true", help="print the report as JSON")
    ver.set_defaults(run=_verify)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.run(args)
    except HrftcError as exc:
        print(f"hrftc-gen {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
