"""`pora`: one console script, one module per subcommand.

Each subcommand module exposes `register(subparsers)`, which adds its parser and sets
`func` (args -> exit code). Modules are imported only when their subcommand runs, so
`pora score` never pays for the server's or the simulator's imports. Bad input is one
convention for every subcommand: it raises `BadInput` or `RequestError` (the contract's), and
`main` prints `pora COMMAND: error: ...` on stderr and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

from service.contract.errors import BadInput, RequestError

__all__ = ["SUBCOMMANDS", "main"]

# name -> (module, one-line help). Modules outside `service` are the simulation client's.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "score": ("service.cli.score", "score candidates with PORA offline (prints the /pora response)"),
    "surrogates": ("service.cli.surrogates", "TTC-1, TTC-2 and density offline (prints the /surrogates response)"),
    "heatmaps": ("service.cli.heatmaps", "predict occupancy heatmaps for a scene (JSON or PNG)"),
    "calibrate": ("service.cli.calibrate", "calibrate the Cox beta from labelled collision episodes"),
    "serve": ("service.cli.serve", "run the REST and gRPC server"),
    "models": ("service.cli.models", "list, show, promote and verify stored models"),
    "train": ("service.cli.train", "train and evaluate the learned occupancy predictor"),
    "sim": ("sim_client.cli", "SUMO scenarios, datasets, sumo2argo and fixed-policy evaluation"),
    "rl": ("sim_client.rl_cli", "train and evaluate PPO controllers against the server"),
    "plan": ("sim_client.planner.cli", "a sampling planner driving a SUMO car through the server at 10 Hz"),
    "study": ("sim_client.study.cli", "labelled crash/safe corpus, separation of the risks, stress collision rates"),
    "bench": ("bench.cli", "run benchmarks (JSON under bench/results/ and a printed table)"),
}


def _module_available(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pora",
        description="PORA risk-scoring service: occupancy heatmaps, PORA and surrogate safety metrics.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_text) in SUBCOMMANDS.items():
        if not _module_available(module):
            continue
        if name == wanted:
            importlib.import_module(module).register(sub)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(args_list)
    args = parser.parse_args(args_list)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        code: int = args.func(args)
    except (BadInput, RequestError) as exc:
        print(f"pora {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
