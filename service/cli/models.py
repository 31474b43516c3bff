"""`pora models list | show | promote | verify`: the model store (SPEC section 9)."""

from __future__ import annotations

import argparse
import json
from typing import Any

__all__ = ["register"]


def _store(args: argparse.Namespace) -> Any:
    from model_store.store import ModelStore

    return ModelStore(args.store)


def _list(args: argparse.Namespace) -> int:
    store = _store(args)
    aliases = store.aliases()
    by_target: dict[str, list[str]] = {}
    for a, t in aliases.items():
        by_target.setdefault(t, []).append(a)
    models = store.models()
    if not models:
        print(f"(no models in {store.root}; the server falls back to the kinematic predictor)")
        return 0
    print(f"{'model':32s} {'created':26s} {'MB':>6s}  {'PR-AUC':>7s} {'S-IoU':>6s}  aliases")
    for spec in models:
        m = store.manifest(spec)
        evaluation: dict[str, Any] = m.get("evaluation") or {}
        summ: dict[str, Any] = evaluation.get("summary") or {}
        first_set: dict[str, Any] = next(iter(summ.values())) if summ else {}
        first: dict[str, Any] = first_set.get("learned") or {}
        print(
            f"{spec:32s} {m.get('created_at', ''):26s} {m.get('weights_bytes', 0) / 1e6:6.2f}  "
            f"{first.get('pr_auc', float('nan')):7.3f} {first.get('soft_iou', float('nan')):6.3f}  "
            f"{','.join(by_target.get(spec, []))}"
        )
    return 0


def _show(args: argparse.Namespace) -> int:
    m = _store(args).manifest(args.spec)
    if not args.full:
        ev = m.get("evaluation", {})
        m = {k: v for k, v in m.items() if k != "evaluation"}
        m["evaluation"] = {k: ev.get(k) for k in ("summary", "verdict", "passes")}
    print(json.dumps(m, indent=1))
    return 0


def _promote(args: argparse.Namespace) -> int:
    from model_store.store import ModelRefused

    store = _store(args)
    m = store.manifest(args.spec)
    if not m.get("evaluation", {}).get("passes", False) and not args.force:
        print(
            f"{args.spec} does not beat the kinematic baseline on its held-out data (manifest evaluation.passes "
            "is false); refusing to promote without --force"
        )
        return 1
    try:
        target = store.promote(args.spec, args.alias)
    except ModelRefused as exc:
        print(str(exc))
        return 1
    print(f"{args.alias} -> {target}")
    return 0


def _verify(args: argparse.Namespace) -> int:
    store = _store(args)
    specs = [args.spec] if args.spec else store.models()
    bad = 0
    for spec in specs:
        r = store.verify(spec)
        bad += not r.ok
        print(f"{'OK  ' if r.ok else 'FAIL'} {r.spec}: {r.message}")
    for alias, target in store.aliases().items():
        if target not in store.models():
            bad += 1
            print(f"FAIL alias {alias} -> {target}: no such model")
    if not specs:
        print(f"(no models in {store.root})")
    return 1 if bad else 0


def _set_beta(args: argparse.Namespace) -> int:
    import hashlib
    from pathlib import Path

    from service.contract.errors import BadInput
    from service.training.beta_record import served_beta

    def load(opt: str, path: str | None) -> tuple[dict[str, Any] | None, dict[str, str] | None]:
        if path is None:
            return None, None
        f = Path(path)
        if not f.is_file():
            raise BadInput(f"{opt} {path}: no such file")
        raw = f.read_bytes()
        try:
            return json.loads(raw), {"file": str(f), "sha256": hashlib.sha256(raw).hexdigest()}
        except json.JSONDecodeError as exc:
            raise BadInput(f"{opt} {path}: not JSON ({exc})") from None

    store = _store(args)
    name, version = store.resolve(args.spec)
    loop, loop_src = load("--closed-loop", args.closed_loop)
    sep, sep_src = load("--separation", args.separation)
    assert loop is not None
    try:
        params = served_beta(
            store.manifest(f"{name}/{version}").get("calibrated_params") or {},
            loop,
            sep,
            {"closed_loop": loop_src, "separation": sep_src},
        )
    except (KeyError, ValueError) as exc:
        raise BadInput(f"--closed-loop/--separation: {exc}") from None
    print(json.dumps({k: params[k] for k in ("beta", "chosen_by")}, indent=1))
    if args.write:
        store.update_manifest(f"{name}/{version}", calibrated_params=params)
        print(f"{name}/{version}: calibrated_params written; the server serves beta {params['beta']:g} by default")
    else:
        print("(not written: add --write to record it in the manifest)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("models", help="list, show, promote and verify stored models")
    p.add_argument("--store", default=None, help="store root (default $PORA_MODEL_STORE or model_store/models)")
    sub = p.add_subparsers(dest="models_command", metavar="COMMAND")
    q = sub.add_parser("list", help="every stored model with its headline metrics and aliases")
    q.set_defaults(func=_list)
    q = sub.add_parser("show", help="a model's manifest")
    q.add_argument("spec", help="production or NAME/VERSION")
    q.add_argument("--full", action="store_true", help="with the whole per-step evaluation")
    q.set_defaults(func=_show)
    q = sub.add_parser("promote", help="point an alias (default production) at a model")
    q.add_argument("spec", help="NAME/VERSION")
    q.add_argument("--alias", default="production")
    q.add_argument("--force", action="store_true", help="promote even if it does not beat the kinematic baseline")
    q.set_defaults(func=_promote)
    q = sub.add_parser("verify", help="check weights against manifest hashes (every model when none is named)")
    q.add_argument("spec", nargs="?", default=None)
    q.set_defaults(func=_verify)
    q = sub.add_parser(
        "set-beta",
        help="record the three beta calibrations and serve the one that wins on the test split",
        description="Keep the labelled calibration already in the manifest, add the separation-optimal beta "
        "(`pora study beta`'s beta.json) and the closed-loop one (`pora study beta-loop`'s beta_loop.json) with "
        "their files' hashes, and set the served default to the candidate with the least collisions + conflicts "
        "per episode on the closed-loop test seeds (service/training/beta_record.py). Prints the choice; "
        "--write records it.",
    )
    q.add_argument("spec", help="production or NAME/VERSION")
    q.add_argument("--closed-loop", required=True, help="beta_loop.json of `pora study beta-loop`")
    q.add_argument("--separation", default=None, help="beta.json of `pora study beta`")
    q.add_argument("--write", action="store_true", help="write calibrated_params into the manifest")
    q.set_defaults(func=_set_beta)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
