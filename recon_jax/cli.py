"""`recon <verb>`: the command-line entry point.

Each verb lives in `recon_jax/commands/<verb>.py` and exposes `add_parser(subparsers)` and
`run(args) -> int`. Verbs are imported lazily so `recon --help` stays fast and a broken optional
dependency of one verb cannot break the others. `UserError` becomes one line on stderr, exit 2;
an OSError that names a path (a file given where a folder is expected, ...) one line, exit 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from recon_jax.errors import UserError

# verb -> module under recon_jax.commands
VERBS = {
    "data": "data",
    "train": "train",
    "predict": "predict",
    "collect": "collect",
    "render": "render",
    "explore": "explore",
    "navigate": "navigate",
    "export": "export",
    "sweep": "sweep",
    "demo": "demo",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        sys.stderr.write(f"recon: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="recon", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="verb", required=True, parser_class=_Parser)
    for module_name in VERBS.values():
        try:
            module = importlib.import_module(f"recon_jax.commands.{module_name}")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("recon_jax.commands"):
                continue  # verb not implemented in this build
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # The raw argv, for verbs that start copies of themselves (`recon explore --devices`).
    args.argv = list(argv if argv is not None else sys.argv[1:])
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        sys.stderr.write(f"recon {args.verb}: error: {e}\n")
        return 2
    except OSError as e:
        if e.filename is None:
            raise
        # A path given on the command line is unusable (a file where a folder is expected, no
        # permission, read-only disk): name it and the reason, exit 1, as for a UserError.
        sys.stderr.write(f"recon {args.verb}: error: {e.filename}: {e.strerror or e}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"recon {args.verb}: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
