"""The errors of a service's calibration bundle, and collection mode: a service started without one (no gRPC).

Scoring, router and a gateway that routes in process may start with no bundle: they serve, and every call that
needs one is refused with ``NoBundle`` (FAILED_PRECONDITION at the RPC edge) whose message names the next
command, until a bundle is promoted (``att bundles promote``, a ReloadBundle on each). The gateway recognises
the router's refusal by ``NO_BUNDLE_PREFIX`` and answers StartEpisode with the same message.
"""

from __future__ import annotations

NO_BUNDLE_PREFIX = "bundle: no calibration bundle is loaded (collection mode)"
NEXT_STEPS = (
    "collect rollouts with `att sim --mode baseline --collect D.npz ...` (it finds the stack's services), "
    "fit a bundle with `att calibrate --dataset D.npz --out BUNDLE`, then serve it with "
    "`att bundles promote BUNDLE`"
)


class BundleMismatch(ValueError):
    """A bundle does not fit the backbone this service expects (id or embedding sizes), or cannot be used."""


class BundleMissing(LookupError):
    """No bundle at the path or under the name given."""


class NoBundle(RuntimeError):
    """A call that needs a calibration bundle reached a service that has none yet."""

    def __init__(self, message: str = f"{NO_BUNDLE_PREFIX}; {NEXT_STEPS}"):
        super().__init__(message)


def is_no_bundle(detail: str) -> bool:
    """Whether a peer's error text is another service's NoBundle."""
    return detail.startswith(NO_BUNDLE_PREFIX)
