"""`att bundles list|show|add|promote|rollback|shadow`: the bundle registry, and promotion to a running stack.

The registry is the bundle root the stack's scoring, router and (routing in process) gateway reload from by name
(``--bundle-root``, default ``$ATT_CACHE_DIR/bundles``; a running stack's is in its ``stack.json``). Every bundle
added is copied to ``ROOT/<bundle_id>/`` (its manifest carries the dataset's hash, its splits and its validation
metrics) and recorded in ``ROOT/registry.json`` with its parent (the bundle in service when it was added, or the
one ``att recalibrate`` started from) and where it came from. ``history`` is the stack of bundles promoted, the
last one in service; ``rollback`` pops it and promotes the one below.

A promotion reaches every process of the stack that holds a bundle (``stack.json``'s ``bundle_holders``) in two
phases: first ``ReloadBundle(validate_only)`` on each, which loads and checks the bundle exactly as the swap
would and changes nothing; only when every process accepts, ``ReloadBundle`` on each. So one process that
refuses (another backbone, a root without the bundle, a process down) leaves every process on its old bundle.
Validating first rather than swapping and undoing keeps the new bundle off the stack until all can take it, and
works from collection mode, where there is no old bundle to swap back to. A swap can still fail after every
validation passed (the process died in between): the processes already swapped are then reloaded with the
bundle they had (when the registry has it) and the promotion is reported refused. Between the swaps of one
promotion the router abstains ("bundle mismatch") on the few requests that see its bundle differ from the
scoring service's: never a decision on mixed bundles.

``shadow BUNDLE`` has the gateway score every StartEpisode with BUNDLE too, beside the bundle in service, and
count where their first decisions disagree (``att_shadow_disagreements_total``), routing as before; ``shadow
none`` stops it. Look at the disagreements, then promote (or not).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import fcntl
import json
import shutil
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from att_wire.options import add_dataclass_arguments, dataclass_from_args
from clients.connection import TOKEN_ENV
from services.common.config import cache_dir
from services.common.paths import bundle_root, check_name

REGISTRY_FILE = "registry.json"
STACK_FILE = "stack.json"


class RegistryError(RuntimeError):
    """The registry could not do what was asked; the message says why and what to do."""


class PromotionRefused(RegistryError):
    """A process refused the bundle; every process keeps the bundle it had (the message names the refusal)."""


# ---------------------------------------------------------------------------------------------------------------
# The registry


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """One writer of the registry at a time (two promotions at once would interleave their swaps)."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".registry.lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def read_registry(root: Path) -> dict[str, Any]:
    path = Path(root) / REGISTRY_FILE
    if not path.exists():
        return {"bundles": {}, "history": []}
    try:
        data = json.loads(path.read_text())
        if not isinstance(data.get("bundles"), dict) or not isinstance(data.get("history"), list):
            raise ValueError("expected 'bundles' (an object) and 'history' (a list)")
    except (ValueError, AttributeError) as exc:
        raise RegistryError(f"{path}: unreadable registry ({exc}); fix or remove it") from None
    return data  # type: ignore[no-any-return]


def _write_registry(root: Path, registry: Mapping[str, Any]) -> None:
    tmp = root / f".{REGISTRY_FILE}.tmp"
    tmp.write_text(json.dumps(registry, indent=2, sort_keys=True) + "\n")
    tmp.replace(root / REGISTRY_FILE)


def in_service(registry: Mapping[str, Any]) -> str | None:
    history = registry.get("history") or []
    return str(history[-1]) if history else None


def _load_manifest(path: Path) -> dict[str, Any]:
    """The manifest of a bundle that loads (checksums, shapes): a broken bundle never enters the registry."""
    from detector import BundleError, CalibrationBundle

    try:
        bundle = CalibrationBundle.load(path)
    except (BundleError, OSError, ValueError, KeyError, TypeError) as exc:
        raise RegistryError(f"bundle: {path} cannot be loaded ({exc})") from None
    return dict(bundle.manifest)


def add_bundle(root: Path, path: str | Path, *, parent: str | None = None) -> str:
    """Copies the bundle at ``path`` into the registry (once: same id, same files) and returns its id.

    ``parent``: the bundle it was derived from; default the manifest's ``parent``, else the one in service."""
    root = Path(root)
    source = Path(path)
    manifest = _load_manifest(source)
    bundle_id = str(manifest["bundle_id"])
    check_name(bundle_id, "bundle_id")
    with _locked(root):
        registry = read_registry(root)
        dest = root / bundle_id
        if not (dest / "manifest.json").exists():
            tmp = Path(tempfile.mkdtemp(prefix=f".{bundle_id}.", dir=root))
            shutil.copytree(source, tmp, dirs_exist_ok=True)
            tmp.replace(dest)
        if bundle_id not in registry["bundles"]:
            registry["bundles"][bundle_id] = {
                "parent": parent or manifest.get("parent") or in_service(registry),
                "added_at": _now(),
                "source": str(source.resolve()),
            }
            _write_registry(root, registry)
    return bundle_id


def bundle_rows(root: Path) -> list[dict[str, Any]]:
    """One row per registered bundle, newest first: id, in service, parent, dataset hash, validation metrics."""
    root = Path(root)
    registry = read_registry(root)
    serving = in_service(registry)
    rows = []
    for bundle_id, entry in registry["bundles"].items():
        try:
            manifest = json.loads((root / bundle_id / "manifest.json").read_text())
        except (OSError, ValueError):
            manifest = {}
        binary = (manifest.get("metrics") or {}).get("binary") or {}
        rows.append(
            {
                "bundle_id": bundle_id,
                "in_service": bundle_id == serving,
                "parent": entry.get("parent"),
                "added_at": entry.get("added_at"),
                "config": manifest.get("config"),
                "backbone_id": manifest.get("backbone_id"),
                "dataset_sha256": ((manifest.get("dataset") or {}).get("sha256") or ""),
                "dataset_rows": (manifest.get("dataset") or {}).get("rows"),
                "balanced_accuracy": binary.get("balanced_accuracy"),
                "roc_auc": binary.get("roc_auc"),
                "calibration": manifest.get("calibration", "outcome-labelled"),
            }
        )
    rows.sort(key=lambda r: str(r["added_at"]), reverse=True)
    return rows


def show_bundle(root: Path, bundle_id: str) -> dict[str, Any]:
    check_name(bundle_id, "bundle_id")
    registry = read_registry(root)
    if bundle_id not in registry["bundles"]:
        raise RegistryError(f"bundle_id: {bundle_id!r} is not in the registry {root} (`att bundles list`)")
    manifest = json.loads((Path(root) / bundle_id / "manifest.json").read_text())
    return {"registry": registry["bundles"][bundle_id], "in_service": in_service(registry) == bundle_id} | {
        "manifest": manifest
    }


# ---------------------------------------------------------------------------------------------------------------
# The stack's processes that hold a bundle


@dataclass(frozen=True)
class Holder:
    """A process that holds a bundle: ``name`` (scoring, router, gateway) and where it listens."""

    name: str
    target: str


@dataclass(frozen=True)
class StackBundles:
    """What a promotion needs of a running stack: its bundle holders, its registry, how to reach them."""

    holders: tuple[Holder, ...]
    root: Path
    security: dict[str, Any]
    gateway: str = ""  # the gateway's host:port (shadow mode)


def read_stack(run_dir: Path | None = None, token: str | None = None) -> StackBundles:
    """The bundle holders and registry of the stack recorded in ``run_dir`` (default $ATT_CACHE_DIR/stack)."""
    from tools.stack.config import default_run_dir
    from tools.stack.security import probe_security

    run_dir = run_dir or default_run_dir()
    path = run_dir / STACK_FILE
    try:
        state = json.loads(path.read_text())
        ports = {s["name"]: int(s["port"]) for s in state["services"]}
    except FileNotFoundError:
        raise RegistryError(f"no stack recorded in {run_dir}; start one with `att stack up`") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise RegistryError(f"{path}: unreadable stack state ({exc})") from None
    host = str(state.get("host", "127.0.0.1"))
    names = state.get("bundle_holders") or ["scoring", "router"]
    holders = tuple(Holder(n, f"{host}:{ports[n]}") for n in names if n in ports)
    security = dict(probe_security(state.get("tls_dir")))
    if token:
        security["token"] = token
    gateway = f"{host}:{ports['gateway']}" if "gateway" in ports else ""
    return StackBundles(holders, Path(state.get("bundle_root") or bundle_root("")), security, gateway)


def _stub(holder: Holder, channel: Any) -> Any:
    from att_wire.pb import router_pb2_grpc, scoring_pb2_grpc

    # A gateway that routes in process serves att.v1.Router's ReloadBundle / GetBundleInfo for its router.
    if holder.name.startswith("scoring"):  # "scoring", or a replica's name under it
        return scoring_pb2_grpc.ScoringStub(channel)
    return router_pb2_grpc.RouterStub(channel)


def _call_each(
    holders: Sequence[Holder], security: Mapping[str, Any], call: Any
) -> dict[str, tuple[Any, str | None]]:
    """``call(stub)`` on every holder: name -> (answer or None, error text or None)."""
    import grpc

    from att_wire.channel import create_channel

    out: dict[str, tuple[Any, str | None]] = {}
    for holder in holders:
        with create_channel(holder.target, **security) as channel:
            try:
                out[holder.name] = (call(_stub(holder, channel)), None)
            except grpc.RpcError as exc:
                code = exc.code().name if isinstance(exc, grpc.Call) else "UNKNOWN"
                details = exc.details() if isinstance(exc, grpc.Call) else str(exc)
                out[holder.name] = (None, f"{holder.name} ({holder.target}) {code}: {details}")
    return out


def served_bundles(
    holders: Sequence[Holder], security: Mapping[str, Any], timeout_s: float = 10.0
) -> dict[str, str]:
    """The bundle id each holder serves ("" in collection mode; "? <error>" when it could not be asked)."""
    from att_wire.pb import scoring_pb2

    answers = _call_each(
        holders,
        security,
        lambda stub: stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=timeout_s),
    )
    return {
        name: (info.bundle_id if error is None else f"? {error}") for name, (info, error) in answers.items()
    }


def stack_mode(served: Mapping[str, str]) -> str:
    """One line: which mode the stack is in, from what its bundle holders serve."""
    ids = set(served.values())
    if any(v.startswith("?") for v in ids):
        return "unknown: " + "; ".join(v[2:] for v in ids if v.startswith("?"))
    if ids == {""}:
        return "collection (no bundle: StartEpisode is refused until `att bundles promote BUNDLE`)"
    if len(ids) == 1:
        return f"routing on bundle {ids.pop()}"
    return (
        "mixed bundles ("
        + ", ".join(f"{n}: {v or 'none'}" for n, v in served.items())
        + "): the router abstains"
    )


def reload_everywhere(
    holders: Sequence[Holder],
    name: str,
    security: Mapping[str, Any],
    *,
    timeout_s: float = 60.0,
    root: Path | None = None,
) -> dict[str, str]:
    """Two-phase: validate ``name`` on every holder, then swap it in on each (see the module docstring).

    Returns holder -> bundle id now served; PromotionRefused (every holder on its old bundle) otherwise."""
    from att_wire.pb import scoring_pb2

    before = served_bundles(holders, security)
    unreachable = [v[2:] for v in before.values() if v.startswith("?")]
    if unreachable:
        raise PromotionRefused(f"promotion of {name!r} refused, nothing changed: " + "; ".join(unreachable))
    checked = _call_each(
        holders,
        security,
        lambda stub: stub.ReloadBundle(
            scoring_pb2.ReloadBundleRequest(name=name, validate_only=True), timeout=timeout_s
        ),
    )
    refusals = [error for _, error in checked.values() if error is not None]
    if refusals:
        raise PromotionRefused(
            f"promotion of {name!r} refused, every process keeps its bundle: " + "; ".join(refusals)
        )
    served: dict[str, str] = {}
    for holder in holders:
        ((info, error),) = _call_each(
            [holder],
            security,
            lambda stub: stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=name), timeout=timeout_s),
        ).values()
        if error is None:
            served[holder.name] = info.bundle_id
            continue
        undone = []
        for done in (h for h in holders if h.name in served):
            old = before[done.name]
            if old and root is not None and (root / old / "manifest.json").exists():
                ((_, undo_error),) = _call_each(
                    [done],
                    security,
                    lambda stub, old=old: stub.ReloadBundle(
                        scoring_pb2.ReloadBundleRequest(name=old), timeout=timeout_s
                    ),
                ).values()
                undone.append(f"{done.name} back on {old}" if undo_error is None else undo_error)
            else:
                undone.append(
                    f"{done.name} stays on {name} (its old bundle {old or 'none'} is not in the registry)"
                )
        raise PromotionRefused(
            f"promotion of {name!r} failed after validation: {error}; "
            + "; ".join(undone or ["nothing swapped"])
        )
    return served


def registered(root: Path, bundle: str) -> str:
    """The registry id of ``bundle``: an id of the registry, a bundle folder under the root, or a bundle folder
    elsewhere (copied in); RegistryError for anything else."""
    if bundle in read_registry(root)["bundles"]:
        return bundle
    with contextlib.suppress(ValueError):
        check_name(bundle, "bundle")
        if (Path(root) / bundle / "manifest.json").is_file():
            return add_bundle(root, Path(root) / bundle)
    if Path(bundle).is_dir():
        return add_bundle(root, bundle)
    raise RegistryError(
        f"bundle: {bundle!r} is neither a bundle id of {root} (`att bundles list`) nor a bundle folder"
    )


def promote(stack: StackBundles, bundle: str, *, action: str = "promote") -> tuple[str, dict[str, str]]:
    """Registers ``bundle`` (an id in the registry, or a bundle folder) and promotes it on every holder."""
    root = stack.root
    bundle_id = registered(root, bundle)
    served = reload_everywhere(stack.holders, bundle_id, stack.security, root=root)
    with _locked(root):
        registry = read_registry(root)
        if action == "rollback":
            registry["history"].pop()
        else:
            registry["history"].append(bundle_id)
        _write_registry(root, registry)
    return bundle_id, served


def shadow(stack: StackBundles, bundle: str, timeout_s: float = 60.0) -> str:
    """Shadow mode: the gateway scores with ``bundle`` (an id or a folder, registered here) beside the bundle in
    service and counts disagreements; "" (or "none") stops it. Returns the shadow bundle id ("" when stopped)."""
    import grpc

    from att_wire.channel import create_channel
    from att_wire.pb import gateway_pb2, gateway_pb2_grpc

    name = "" if bundle in ("", "none") else registered(stack.root, bundle)
    if not stack.gateway:
        raise RegistryError("shadow: the stack records no gateway")
    with create_channel(stack.gateway, **stack.security) as channel:
        try:
            reply = gateway_pb2_grpc.GatewayStub(channel).ShadowBundle(
                gateway_pb2.ShadowBundleRequest(name=name), timeout=timeout_s
            )
        except grpc.RpcError as exc:
            code = exc.code().name if isinstance(exc, grpc.Call) else "UNKNOWN"
            raise RegistryError(f"shadow: the gateway refused {name!r}: {code}: {exc.details()}") from None
    return str(reply.bundle_id)


def rollback(stack: StackBundles) -> tuple[str, dict[str, str]]:
    """Promotes the bundle that was in service before the current one."""
    history = read_registry(stack.root)["history"]
    if len(history) < 2:
        raise RegistryError(
            f"rollback: {len(history)} bundle(s) promoted from {stack.root}; nothing earlier to go back to"
        )
    return promote(stack, str(history[-2]), action="rollback")


# ---------------------------------------------------------------------------------------------------------------
# The command line


def registry_root(root: str | None, run_dir: str | None) -> Path:
    """``root`` if given, else the stack's (its stack.json in ``run_dir``), else $ATT_CACHE_DIR/bundles."""
    if root:
        return Path(root)
    try:
        state = json.loads(
            (Path(run_dir) if run_dir else cache_dir() / "stack").joinpath(STACK_FILE).read_text()
        )
        return Path(state.get("bundle_root") or bundle_root(""))
    except (OSError, ValueError, AttributeError):
        return bundle_root("")


@dataclass(frozen=True)
class BundlesOptions:
    """`att bundles ACTION [BUNDLE]`: what to do, to which bundle, on which stack and registry."""

    action: str = field(
        metadata={"positional": True, "choices": ("list", "show", "add", "promote", "rollback", "shadow")}
    )
    bundle: str = field(
        default="",
        metadata={
            "positional": True,
            "help": "show / promote / shadow: a bundle id; add / promote / shadow: a bundle folder; shadow none: "
            "stop",
            "default_text": None,
        },
    )
    run_dir: str = field(
        default="", metadata={"help": "the running stack's run dir", "default_text": "$ATT_CACHE_DIR/stack"}
    )
    root: str = field(
        default="", metadata={"help": "the registry", "default_text": "the stack's --bundle-root"}
    )
    token: str | None = field(
        default=None,
        repr=False,
        metadata={
            "help": "an admin token when the stack requires tokens",
            "env": TOKEN_ENV,
            "default_text": f"env {TOKEN_ENV}",
        },
    )


def _cmd(args: argparse.Namespace) -> int:
    try:
        options = dataclass_from_args(BundlesOptions, args)
        root = registry_root(options.root, options.run_dir)
        if options.action == "list":
            rows = bundle_rows(root)
            if not rows:
                print(f"no bundles registered in {root}")
            for r in rows:
                mark = "*" if r["in_service"] else " "

                def num(v: Any) -> str:
                    return "-" if v is None else f"{float(v):.3f}"

                print(
                    f"{mark} {r['bundle_id']:<28} bal.acc {num(r['balanced_accuracy'])}  roc_auc {num(r['roc_auc'])}"
                    f"  D {str(r['dataset_sha256'])[:12] or '-'} ({r['dataset_rows']} rows)  parent {r['parent']}"
                    f"  {r['added_at']}"
                )
        elif options.action == "show":
            if not options.bundle:
                raise RegistryError("show: name the bundle id")
            print(json.dumps(show_bundle(root, options.bundle), indent=2, sort_keys=True))
        elif options.action == "add":
            if not options.bundle:
                raise RegistryError("add: name the bundle folder")
            print(add_bundle(root, options.bundle))
        else:
            stack = read_stack(Path(options.run_dir) if options.run_dir else None, options.token)
            if options.root:
                stack = StackBundles(stack.holders, Path(options.root), stack.security, stack.gateway)
            if options.action == "shadow":
                shadowed = shadow(stack, options.bundle)
                print(
                    f"shadow: the gateway scores with {shadowed} beside the bundle in service"
                    if shadowed
                    else "shadow: off"
                )
                return 0
            if options.action == "promote":
                if not options.bundle:
                    raise RegistryError("promote: name the bundle (an id of `att bundles list`, or a folder)")
                bundle_id, served = promote(stack, options.bundle)
            else:
                bundle_id, served = rollback(stack)
            print(f"{options.action}: {bundle_id} now served by {', '.join(served)}")
    except (RegistryError, ValueError) as exc:
        print(f"att bundles {args.action}: {exc}", file=sys.stderr)
        return 1
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "bundles",
        help="the bundle registry: list / show / add / promote / rollback",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_arguments(p, BundlesOptions)
    p.set_defaults(func=_cmd)
