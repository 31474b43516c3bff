"""What the simulation commands share: the one error convention and their argument types.

Refused input becomes the contract's BadInput, which `pora`'s main prints as
`pora COMMAND: error: ...` and exits 2, for every subcommand.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from service.contract.errors import BadInput
from sim_client.demand import LEVELS

__all__ = [
    "ENT_COEF_HELP",
    "OBSERVATION_CHOICES",
    "SCENARIO_CHOICES",
    "SCENARIO_CHOICE_HELP",
    "SPEED_CAP_HELP",
    "add_episode_limit",
    "guard",
    "levels",
    "non_negative_float",
    "positive_float",
    "positive_int",
    "unit",
]

# sim_client.env.OBSERVATIONS, spelled out so that --help imports no SUMO (tests/rl/test_rl_env.py
# checks that the two agree).
OBSERVATION_CHOICES = ("latent", "state", "latent+route", "state+route", "latent+route+lead", "state+route+lead")
SCENARIO_CHOICES = ("episodes", "steps")  # sim_client.rl.ScenarioChoice, spelled out for the same reason
SCENARIO_CHOICE_HELP = (
    "how each training episode's scenario is chosen: episodes (each alike, the default) or steps (the one "
    "with the fewest decision steps so far: each scenario the same share of the experience; the highway's "
    "3 km episodes are otherwise most of it)"
)
SPEED_CAP_HELP = (
    "pay progress only up to this x the lane's speed limit (RewardWeights.speed_cap; e.g. 1.0: driving "
    "faster than the limit earns nothing more; default: every metre pays); a run resumes only with its own"
)

MAX_ACCEL_HELP = "m/s², the throttle's +1 (EnvConfig.max_accel_mps2; default 2.5); a run resumes only with its own"
MAX_DECEL_HELP = (
    "m/s², the throttle's -1 (EnvConfig.max_decel_mps2; default 5.0). Equal limits make zero-mean exploration "
    "noise accelerate as much as it brakes; a run resumes only with its own, and is evaluated with them"
)

ENT_COEF_HELP = (
    "PPO's entropy bonus (TrainConfig.ent_coef; default 0, CleanRL's for continuous control): above 0 the "
    "policy is paid to keep exploring late (its action noise otherwise collapses within 25,000 steps here); "
    "a run resumes only with its own"
)


def guard(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """The platform's refusals of its input (a bad file, a SUMO tool failing on it) as `BadInput`."""

    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except BadInput:
            raise
        except (ValueError, FileNotFoundError, KeyError) as exc:
            raise BadInput(str(exc).strip("'\"")) from None
        except RuntimeError as exc:  # a SUMO tool failed on the input
            raise BadInput(str(exc)) from None

    return run


def levels(text: str) -> tuple[str, ...]:
    """A comma list of demand levels (low, free, congested)."""
    out = tuple(x.strip() for x in text.split(",") if x.strip())
    if not out or any(x not in LEVELS for x in out):
        raise argparse.ArgumentTypeError(f"levels must be a comma list of {', '.join(LEVELS)}; got {text!r}")
    return out


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and v != float("inf")):  # NaN fails v > 0
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return v


def non_negative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (v >= 0 and v != float("inf")):  # NaN fails v >= 0
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def unit(name: str) -> Callable[[str], float]:
    """An argument type for a number in [0, 1], named in its error."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number in [0, 1], got {text!r}") from None
        if not 0.0 <= v <= 1.0:
            raise argparse.ArgumentTypeError(f"{name}: expected a number in [0, 1], got {text!r}")
        return v

    return parse


def add_episode_limit(p: argparse.ArgumentParser) -> None:
    """`--max-episode-s`, the driving episodes' time limit (train and both evaluations)."""
    p.add_argument(
        "--max-episode-s",
        type=float,
        default=None,
        help="s, the time limit (default: 2 x the time SUMO's driver is expected to take for the route)",
    )
