"""`pora score REQUEST.json`: a PoraRequest scored offline, printing the /pora response body."""

from __future__ import annotations

import argparse

from service.cli.body_command import register_body_command
from service.contract.schemas import PoraRequest

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    register_body_command(
        sub,
        "score",
        "score candidates with PORA offline (prints the /pora response)",
        "Read a PoraRequest (SPEC section 8: a scene plus 'predictor', or precomputed 'heatmaps' with "
        "'av' and 'participants'; 'candidates'; optional 'params') and print the PoraResponse JSON "
        "that POST /pora would return. Bad input: exit code 2 and the reason on stderr.",
        PoraRequest,
        lambda engine, req: engine.pora(req),
    )
